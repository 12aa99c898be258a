//! `rtrl sim`: play or host the synthetic game, print its tracks' reference laps, or draw its
//! pictures.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use capture::Frame;
use clap::Args;
use tracks::catalogue::BUILT_IN;
use tracks::drawing::{draw_hud, draw_map};
use tracks::game::{self, GameOptions};
use tracks::render::{Appearance, Camera, Raster, Renderer};
use tracks::{Autopilot, CarParams, Track, World};

#[derive(Args, Debug)]
pub struct SimArgs {
    /// Track: a built-in name (classic, oval, technical, long), generated-SEED, or a .toml file.
    #[arg(long)]
    track: Option<String>,
    /// Window size, WIDTHxHEIGHT.
    #[arg(long, default_value = "958x488", value_parser = parse_size)]
    size: (usize, usize),
    /// Telemetry port on 127.0.0.1 (0 picks a free one).
    #[arg(long, default_value_t = 9000)]
    port: u16,
    /// Let the autopilot drive.
    #[arg(long)]
    autopilot: bool,
    /// No window: physics and telemetry only.
    #[arg(long)]
    headless: bool,
    /// Hide the speed and time display.
    #[arg(long)]
    no_hud: bool,
    /// Vary colours and brightness with this seed.
    #[arg(long)]
    vary_look: Option<u64>,
    /// Frames (and telemetry frames) per second.
    #[arg(long, default_value_t = 100.0)]
    fps: f64,
    /// Simulated seconds per real second.
    #[arg(long, default_value_t = 1.0)]
    time_scale: f64,
    /// Quit after this many seconds.
    #[arg(long)]
    seconds: Option<f64>,
    /// Print each track's length, limit lap time and autopilot lap time, then quit.
    #[arg(long)]
    info: bool,
    /// Write a driver's-view frame and a top-down map with the autopilot's line into DIR, then quit.
    #[arg(long, value_name = "DIR")]
    pictures: Option<PathBuf>,
}

fn parse_size(text: &str) -> Result<(usize, usize), String> {
    let (w, h) = text
        .split_once('x')
        .ok_or_else(|| format!("`{text}` is not WIDTHxHEIGHT"))?;
    let parse = |v: &str| {
        v.parse::<usize>()
            .ok()
            .filter(|&v| (16..=8192).contains(&v))
    };
    match (parse(w), parse(h)) {
        (Some(w), Some(h)) => Ok((w, h)),
        _ => Err(format!(
            "`{text}`: width and height must be 16 to 8192 pixels"
        )),
    }
}

pub fn run(args: SimArgs) -> anyhow::Result<()> {
    if args.info {
        let names: Vec<String> = match &args.track {
            Some(track) => vec![track.clone()],
            None => BUILT_IN.iter().map(|(name, _)| name.to_string()).collect(),
        };
        return info(&names);
    }
    let track = Arc::new(tracks::find(args.track.as_deref().unwrap_or("classic"))?);
    if let Some(dir) = &args.pictures {
        return pictures(track, args.size, dir);
    }
    let options = GameOptions {
        width: args.size.0,
        height: args.size.1,
        telemetry_address: format!("127.0.0.1:{}", args.port),
        autopilot: args.autopilot,
        headless: args.headless,
        hud: !args.no_hud,
        appearance: args.vary_look.map(Appearance::varied).unwrap_or_default(),
        frame_rate: args.fps,
        time_scale: args.time_scale,
        duration: args.seconds.map(Duration::from_secs_f64),
    };
    anyhow::ensure!(
        args.fps > 0.0 && args.time_scale > 0.0,
        "--fps and --time-scale must be positive"
    );
    let stop = crate::stop::stop_flag()?;
    let name = track.name.clone();
    let report = game::run(track, &options, stop, |address| {
        println!("rtrl sim: track {name}, telemetry on {address}");
    })?;
    match report.finish_time {
        Some(time) => println!("finished in {time:.2} s"),
        None => println!("not finished"),
    }
    Ok(())
}

fn info(names: &[String]) -> anyhow::Result<()> {
    println!(
        "{:<14} {:>9} {:>11} {:>13} {:>6}",
        "track", "length m", "limit lap s", "autopilot s", "walls"
    );
    for name in names {
        let track = Arc::new(tracks::find(name)?);
        let mut world = World::new(track.clone(), CarParams::default());
        let pilot = Autopilot::new(&world);
        let lap = pilot.drive_lap(&mut world, 0.05, 900.0);
        let autopilot = lap
            .finish_time
            .map_or_else(|| "no finish".to_owned(), |t| format!("{t:.2}"));
        println!(
            "{:<14} {:>9.0} {:>11.2} {:>13} {:>6}",
            track.name,
            track.race_length,
            pilot.profile().lap_time,
            autopilot,
            lap.wall_contacts
        );
    }
    Ok(())
}

/// The view 8 s into an autopilot lap, and the map with the whole lap's line.
fn pictures(track: Arc<Track>, (width, height): (usize, usize), dir: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let raster = Arc::new(Raster::new(&track));
    let mut world = World::new(track.clone(), CarParams::default());
    let pilot = Autopilot::new(&world);
    let lap = pilot.drive_lap(&mut world, 0.05, 900.0);
    let (map, map_height) = draw_map(&track, &raster, &lap.trajectory, 800);
    let map_path = dir.join(format!("{}-map.png", track.name));
    save(map, 800, map_height, &map_path)?;

    world.reset();
    while world.time() < 8.0 {
        let action = pilot.act(&world);
        world.advance(action, 0.05);
    }
    let renderer = Renderer::new(
        &track,
        raster,
        width,
        height,
        Camera::default(),
        Appearance::default(),
    );
    let mut frame = vec![0; 4 * width * height];
    renderer.render(world.pose(), &mut frame);
    draw_hud(
        &mut frame,
        width,
        f64::from(world.telemetry().speed),
        world.time(),
    );
    let view_path = dir.join(format!("{}-view-{width}x{height}.png", track.name));
    save(frame, width, height, &view_path)?;
    println!("wrote {} and {}", view_path.display(), map_path.display());
    Ok(())
}

fn save(rgba: Vec<u8>, width: usize, height: usize, path: &Path) -> anyhow::Result<()> {
    Frame::from_rgba(width as u32, height as u32, rgba, Instant::now())?.save_png(path)?;
    Ok(())
}
