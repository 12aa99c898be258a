//! `rtrl keys`: holds an action on the keyboard for a while, to check that the game (or
//! `rtrl sim`) receives rtrl's inputs. Keys are let go at the end, on Ctrl-C and on panic.

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use clap::Args;
use control::keyboard::{Layout, RespawnKey};
use control::{Action, Controller, KeyboardConfig, KeyboardController};

#[derive(Args, Debug)]
pub struct KeysArgs {
    /// The action to hold: GAS,BRAKE,STEER, each in [-1, 1] (steer right-positive).
    #[arg(long, default_value = "1,0,0", value_parser = parse_action, allow_hyphen_values = true)]
    action: Action,
    /// How long to hold it: a number of seconds in [0, 3600].
    #[arg(long, default_value_t = 2.0, value_parser = parse_seconds)]
    seconds: f64,
    /// Arrow keys or WASD.
    #[arg(long, default_value = "arrows", value_parser = parse_layout)]
    layout: Layout,
    /// Respawn first (Delete; `--backspace` for Backspace).
    #[arg(long)]
    respawn: bool,
    #[arg(long)]
    backspace: bool,
}

fn parse_action(text: &str) -> Result<Action, String> {
    let values: Vec<f32> = text
        .split(',')
        .map(|v| v.trim().parse::<f32>().map_err(|e| format!("`{v}`: {e}")))
        .collect::<Result<_, _>>()?;
    match values[..] {
        [gas, brake, steer] => Ok(Action::new(gas, brake, steer)),
        _ => Err(format!("`{text}`: expected GAS,BRAKE,STEER")),
    }
}

/// Seconds to hold keys: finite, at most an hour (a `Duration` of infinity or NaN panics).
fn parse_seconds(text: &str) -> Result<f64, String> {
    let seconds: f64 = text.parse().map_err(|e| format!("`{text}`: {e}"))?;
    if (0.0..=3600.0).contains(&seconds) {
        Ok(seconds)
    } else {
        Err(format!("`{text}`: give a number of seconds from 0 to 3600"))
    }
}

fn parse_layout(text: &str) -> Result<Layout, String> {
    match text {
        "arrows" => Ok(Layout::Arrows),
        "wasd" => Ok(Layout::Wasd),
        _ => Err(format!("unknown layout `{text}`: use arrows or wasd")),
    }
}

pub fn run(args: KeysArgs, configured: &KeyboardConfig) -> anyhow::Result<()> {
    let stop = crate::stop::stop_flag()?;
    let config = KeyboardConfig {
        layout: args.layout,
        respawn: if args.backspace {
            RespawnKey::Backspace
        } else {
            RespawnKey::Delete
        },
        ..configured.clone()
    };
    // Dropped on every way out of this function: normal end, Ctrl-C (the loop stops), error
    // or panic (unwinding).
    let mut keyboard = KeyboardController::new(&config)?;
    if args.respawn {
        keyboard.respawn()?;
    }
    keyboard.apply(args.action)?;
    println!(
        "holding {:?} for {} s (Ctrl-C lets go)",
        args.action, args.seconds
    );
    let until = Instant::now() + Duration::from_secs_f64(args.seconds);
    while Instant::now() < until && !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(10));
    }
    keyboard.release_all()?;
    println!("released");
    Ok(())
}
