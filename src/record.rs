//! `rtrl record`: a demonstration lap from the telemetry feed (a person driving the game or
//! `rtrl sim`), or from the synthetic world's autopilot, resampled and written atomically.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use env::LiveConfig;
use env::record_autopilot;
use env::sim::SimConfig;
use indicatif::{ProgressBar, ProgressStyle};
use reward::{ReferencePath, TelemetryClient};
use tracks::{Autopilot, CarParams, World};

use crate::config::Config;

#[derive(Args, Debug)]
pub struct RecordArgs {
    /// The telemetry feed to record from.
    #[arg(long, default_value = "127.0.0.1:9000")]
    telemetry: String,
    /// Record the autopilot in the synthetic world instead of the feed.
    #[arg(long)]
    sim: bool,
    /// With --sim: the track.
    #[arg(long, default_value = "classic")]
    track: String,
    /// Where to write the path (default: tracks/paths/MAP.path.json with --map, where the
    /// trackmania profile looks for it; tracks/paths/TRACK.path.json with --sim).
    #[arg(long)]
    out: Option<PathBuf>,
    /// The TrackMania map being driven: names the path file (`[live] map` finds it).
    #[arg(long, conflicts_with = "sim")]
    map: Option<String>,
    /// Metres between the path's points.
    #[arg(long, default_value_t = 0.1)]
    spacing: f64,
    /// Give up when the feed sends nothing for this many seconds.
    #[arg(long, default_value_t = 10.0)]
    silence: f64,
    /// With --sim: record the autopilot's lap as a demonstration for `[train] demonstrations`
    /// instead of a path: a sequence folder of frames at the `[sim]` size, each with its
    /// telemetry and the action chosen from it.
    #[arg(long, value_name = "DIR")]
    frames: Option<PathBuf>,
}

pub fn run(args: RecordArgs, config: &Config) -> anyhow::Result<()> {
    anyhow::ensure!(args.spacing > 0.0, "--spacing must be positive");
    if let Some(dir) = &args.frames {
        anyhow::ensure!(
            args.sim,
            "--frames records the synthetic world's autopilot: add --sim"
        );
        let sim = SimConfig {
            track: args.track.clone(),
            ..config.sim.clone()
        };
        let summary = record_autopilot(&sim, &config.racing(), config.seed, dir)?;
        println!(
            "wrote {}: the autopilot's {} steps on {} ({}, return {:.1}); train with it: \
             [train] demonstrations = [\"{}\"]",
            dir.display(),
            summary.steps,
            args.track,
            if summary.finished {
                "finished"
            } else {
                "not finished"
            },
            summary.episode_return,
            dir.display()
        );
        return Ok(());
    }
    let (positions, source, out) = if args.sim {
        let out = args
            .out
            .clone()
            .unwrap_or_else(|| PathBuf::from(format!("tracks/paths/{}.path.json", args.track)));
        (
            autopilot_lap(&args.track)?,
            format!("rtrl autopilot, track {}", args.track),
            out,
        )
    } else {
        let out = match (&args.out, &args.map) {
            (Some(out), _) => out.clone(),
            (None, Some(map)) => LiveConfig::map_path(map),
            (None, None) => anyhow::bail!("name the map (--map NAME) or the file (--out FILE)"),
        };
        (
            feed_lap(&args)?,
            format!("telemetry {}", args.telemetry),
            out,
        )
    };
    let path = ReferencePath::resample(&positions, args.spacing, &source)?;
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    path.save(&out)?;
    println!(
        "wrote {}: {:.1} m, {} points every {} m",
        out.display(),
        path.length,
        path.points.len(),
        path.spacing
    );
    Ok(())
}

/// Positions of every physics step of the autopilot's lap, from the start to the finish.
fn autopilot_lap(track: &str) -> anyhow::Result<Vec<[f64; 3]>> {
    let mut world = World::new(Arc::new(tracks::find(track)?), CarParams::default());
    Autopilot::new(&world)
        .record_lap(&mut world, 900.0)
        .with_context(|| format!("the autopilot did not finish {track}"))
}

/// Positions from the feed: from the first movement to the finish flag. Ctrl-C gives up and
/// writes nothing.
fn feed_lap(args: &RecordArgs) -> anyhow::Result<Vec<[f64; 3]>> {
    let client = TelemetryClient::connect(&args.telemetry)?;
    let silence = Duration::from_secs_f64(args.silence);
    let stop = crate::stop::stop_flag()?;
    let bar = ProgressBar::new_spinner()
        .with_style(ProgressStyle::with_template("{spinner} {msg}").expect("a valid template"));
    bar.set_message(format!("waiting for telemetry on {}", args.telemetry));
    let first = client.wait_newer(0, silence)?;
    let start = first.telemetry.position();
    bar.set_message("waiting for the car to move (drive the lap to the finish; Ctrl-C gives up)");
    let mut positions = Vec::new();
    let mut sequence = first.sequence;
    let mut driven = 0.0;
    loop {
        anyhow::ensure!(
            !stop.load(Ordering::Relaxed),
            "interrupted: nothing written"
        );
        let received = match client.wait_newer(sequence, Duration::from_millis(200)) {
            Ok(received) => received,
            Err(_) if client.latest().is_some_and(|r| r.age() < silence) => continue,
            Err(e) => return Err(e.into()),
        };
        sequence = received.sequence;
        let telemetry = received.telemetry;
        let here = telemetry.position();
        if positions.is_empty() {
            let moved = (0..3)
                .map(|i| (here[i] - start[i]).powi(2))
                .sum::<f64>()
                .sqrt();
            if moved < 0.05 && telemetry.speed.abs() < 1.0 {
                continue;
            }
            positions.push(start);
        }
        let last = *positions.last().expect("not empty");
        driven += (0..3)
            .map(|i| (here[i] - last[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        positions.push(here);
        bar.set_message(format!(
            "recording: {driven:.0} m, {:.0} km/h",
            telemetry.speed
        ));
        bar.tick();
        if telemetry.is_finished() {
            bar.finish_with_message(format!("finished after {driven:.0} m"));
            return Ok(positions);
        }
    }
}
