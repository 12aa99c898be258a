//! `rtrl check`, `rtrl replay`, `rtrl capture`: the observation pipeline on one picture, a live
//! window or a recorded sequence.

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::Context;
use capture::picture::{draw_lidar, stack_picture};
use capture::sequence::SequenceWriter;
use capture::{CaptureMethod, Frame, FrameSource, FrameStack, Lidar, Sequence, WindowCapture};
use clap::Args;
use reward::TelemetryClient;
use serde_json::json;

use crate::config::Config;

#[derive(Args, Debug)]
pub struct CheckArgs {
    /// A PNG frame to run the lidar on.
    #[arg(long, conflicts_with = "live", required_unless_present = "live")]
    frame: Option<PathBuf>,
    /// Capture a live window instead, continuously.
    #[arg(long)]
    live: bool,
    /// Title of the window to capture.
    #[arg(long, default_value = "rtrl-sim")]
    window: String,
    /// Capture path: auto, xcap or shm.
    #[arg(long, default_value = "auto")]
    method: CaptureMethod,
    /// Where pictures go: a PNG file for --frame, a folder for --live.
    #[arg(long)]
    out: Option<PathBuf>,
    /// With --live: write a picture every N frames.
    #[arg(long, default_value_t = 100)]
    every: usize,
    /// With --live: stop after N frames (default: until Ctrl-C).
    #[arg(long)]
    frames: Option<usize>,
    /// With --live: the telemetry feed the speed comes from.
    #[arg(long, default_value = "127.0.0.1:9000")]
    telemetry: String,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
pub struct ReplayArgs {
    /// A recorded sequence folder.
    dir: PathBuf,
    /// One JSON object per frame, then a summary object.
    #[arg(long)]
    json: bool,
    /// Write the frame stack after the last frame as a PNG (images side by side, oldest left).
    #[arg(long)]
    stack_png: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct CaptureArgs {
    /// Title of the window to record.
    #[arg(long, default_value = "rtrl-sim")]
    window: String,
    /// Folder to create for the sequence.
    #[arg(long)]
    out: PathBuf,
    /// How long to record.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Frames per second.
    #[arg(long, default_value_t = 20.0)]
    fps: f64,
    /// Capture path: auto, xcap or shm.
    #[arg(long, default_value = "auto")]
    method: CaptureMethod,
    /// Store the telemetry feed's newest frame with every frame (a demonstration for
    /// `[train] demonstrations`: drive a lap while it records).
    #[arg(long, value_name = "ADDR")]
    telemetry: Option<String>,
}

fn micros(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e6
}

fn save_png(rgba: Vec<u8>, width: usize, height: usize, path: &Path) -> anyhow::Result<()> {
    Frame::from_rgba(width as u32, height as u32, rgba, Instant::now())?.save_png(path)?;
    Ok(())
}

/// A frame with its lidar beams drawn on it.
fn lidar_picture(frame: &Frame, lidar: &Lidar, scan: &[f32], path: &Path) -> anyhow::Result<()> {
    let (width, height) = (frame.width() as usize, frame.height() as usize);
    let mut rgba = frame.rgba().to_vec();
    draw_lidar(&mut rgba, width, height, lidar, scan);
    save_png(rgba, width, height, path)
}

fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

pub fn check(args: CheckArgs, config: &Config) -> anyhow::Result<()> {
    match &args.frame {
        Some(path) => check_frame(path, &args, config),
        None => check_live(&args, config),
    }
}

fn check_frame(path: &Path, args: &CheckArgs, config: &Config) -> anyhow::Result<()> {
    let frame = Frame::load_png(path)?;
    let (width, height) = (frame.width() as usize, frame.height() as usize);
    let lidar = Lidar::new(config.lidar.clone(), width, height)?;
    let mut scan = vec![0.0; lidar.beam_count()];
    let started = Instant::now();
    lidar.scan_rgba(frame.rgba(), width, height, &mut scan)?;
    let lidar_us = micros(started);
    if let Some(out) = &args.out {
        lidar_picture(&frame, &lidar, &scan, out)?;
    }
    if args.json {
        println!(
            "{}",
            json!({"lidar": scan, "width": width, "height": height, "lidar_us": lidar_us})
        );
    } else {
        println!(
            "{} ({width}×{height}): lidar {scan:?} in {lidar_us:.1} µs",
            path.display()
        );
        if let Some(out) = &args.out {
            println!("picture: {}", out.display());
        }
    }
    Ok(())
}

fn check_live(args: &CheckArgs, config: &Config) -> anyhow::Result<()> {
    let mut window = WindowCapture::open(&args.window, None, args.method)?;
    let (width, height) = window.size();
    let (width, height) = (width as usize, height as usize);
    let lidar = Lidar::new(config.lidar.clone(), width, height)?;
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("rtrl-check"));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    println!(
        "capturing `{}` ({width}×{height}) with {}; pictures every {} frames in {} (Ctrl-C stops)",
        args.window,
        window.method(),
        args.every,
        out.display()
    );
    let telemetry = TelemetryClient::connect(&args.telemetry)?;
    if let Err(e) = telemetry.wait_newer(0, Duration::from_secs(2)) {
        tracing::warn!("{e}; carrying on without speed");
    }
    let stop = crate::stop_flag()?;
    let mut scan = vec![0.0; lidar.beam_count()];
    let (mut capture_us, mut lidar_us) = (Vec::new(), Vec::new());
    let mut index = 0;
    while !stop.load(Ordering::Relaxed) && args.frames.is_none_or(|n| index < n) {
        let started = Instant::now();
        let frame = window.capture()?;
        capture_us.push(micros(started));
        let started = Instant::now();
        lidar.scan_rgba(frame.rgba(), width, height, &mut scan)?;
        lidar_us.push(micros(started));
        let latest = telemetry.latest();
        let speed = latest.map(|r| r.telemetry.speed);
        let age_ms = latest.map(|r| r.age().as_secs_f64() * 1e3);
        if args.json {
            println!(
                "{}",
                json!({"frame": index, "lidar": scan, "speed": speed, "telemetry_age_ms": age_ms,
                       "capture_us": capture_us[index], "lidar_us": lidar_us[index]})
            );
        } else {
            let speed = match (speed, age_ms) {
                (Some(speed), Some(age)) => format!("{speed:.1} km/h ({age:.0} ms old)"),
                _ => "no telemetry".to_owned(),
            };
            println!(
                "frame {index}: lidar {scan:?} | speed {speed} | capture {:.2} ms, lidar {:.1} µs",
                capture_us[index] / 1e3,
                lidar_us[index]
            );
        }
        if index % args.every.max(1) == 0 {
            lidar_picture(
                &frame,
                &lidar,
                &scan,
                &out.join(format!("check-{index:06}.png")),
            )?;
        }
        index += 1;
    }
    println!(
        "{index} frames: median capture {:.2} ms, median lidar {:.1} µs",
        median(&mut capture_us) / 1e3,
        median(&mut lidar_us)
    );
    Ok(())
}

pub fn replay(args: ReplayArgs, config: &Config) -> anyhow::Result<()> {
    let sequence = Sequence::open(&args.dir)?;
    let meta = sequence.meta().clone();
    let (width, height) = (meta.width as usize, meta.height as usize);
    let lidar = Lidar::new(config.lidar.clone(), width, height)?;
    let mut stack = FrameStack::from_config(width, height, &config.images);
    let mut scan = vec![0.0; lidar.beam_count()];
    let (mut load_us, mut lidar_us, mut stack_us) = (Vec::new(), Vec::new(), Vec::new());
    if !args.json {
        println!(
            "{}: {} frames of {width}×{height} from {}",
            args.dir.display(),
            meta.frames,
            meta.source
        );
    }
    let records = sequence.records().to_vec();
    let mut source = sequence.into_source();
    for record in &records {
        let started = Instant::now();
        let frame = source.next_frame()?.context("sequence ended early")?;
        load_us.push(micros(started));
        let started = Instant::now();
        lidar.scan_rgba(frame.rgba(), width, height, &mut scan)?;
        lidar_us.push(micros(started));
        let started = Instant::now();
        if record.index == 0 {
            stack.reset(&frame);
        } else {
            stack.push(&frame);
        }
        stack_us.push(micros(started));
        let means: Vec<f64> = stack
            .images()
            .map(|image| image.iter().map(|&v| f64::from(v)).sum::<f64>() / image.len() as f64)
            .collect();
        let k = record.index;
        if args.json {
            println!(
                "{}",
                json!({"index": k, "time": record.time, "lidar": scan, "stack_means": means,
                       "load_us": load_us[k], "lidar_us": lidar_us[k], "stack_us": stack_us[k]})
            );
        } else {
            println!(
                "frame {k} t={:.3}s lidar {scan:?} | load {:.2} ms, lidar {:.1} µs, stack {:.1} µs",
                record.time,
                load_us[k] / 1e3,
                lidar_us[k],
                stack_us[k]
            );
        }
    }
    if let Some(path) = &args.stack_png {
        let (rgba, width, height) = stack_picture(&stack, 1);
        save_png(rgba, width, height, path)?;
    }
    let summary = json!({
        "frames": records.len(),
        "median_load_us": median(&mut load_us),
        "median_lidar_us": median(&mut lidar_us),
        "median_stack_us": median(&mut stack_us),
    });
    if args.json {
        println!("{summary}");
    } else {
        println!("summary: {summary}");
    }
    Ok(())
}

pub fn capture(args: CaptureArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.fps > 0.0 && args.seconds > 0.0,
        "--fps and --seconds must be positive"
    );
    let mut window = WindowCapture::open(&args.window, None, args.method)?;
    let mut writer = SequenceWriter::create(
        &args.out,
        &format!("window `{}` via {}", args.window, window.method()),
    )?;
    let feed = match &args.telemetry {
        Some(address) => {
            let client = TelemetryClient::connect(address)?;
            client.wait_newer(0, Duration::from_secs(10))?;
            Some(client)
        }
        None => None,
    };
    let stop = crate::stop_flag()?;
    let period = Duration::from_secs_f64(1.0 / args.fps);
    let started = Instant::now();
    let mut next = started;
    while !stop.load(Ordering::Relaxed) && started.elapsed().as_secs_f64() < args.seconds {
        let frame = window.capture()?;
        let telemetry = match &feed {
            Some(feed) => {
                let received = feed.latest().context("the telemetry feed stopped")?;
                anyhow::ensure!(
                    received.age() < Duration::from_secs(2),
                    "the telemetry feed went silent {:.1} s ago: stopped recording",
                    received.age().as_secs_f64()
                );
                Some(received.telemetry.to_array())
            }
            None => None,
        };
        writer.push(&frame, telemetry, None)?;
        next += period;
        if let Some(rest) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(rest);
        }
    }
    let frames = writer.len();
    let path = writer.finish()?;
    println!("recorded {frames} frames into {}", path.display());
    Ok(())
}
