//! `rtrl check`, `rtrl replay`, `rtrl capture`: the observation pipeline on one picture, a live
//! window or a recorded sequence. `check` and `replay` build observations with the observer
//! the envs use (`env::ObservationBuilder`), so they print the floats a policy reads, and the progress
//! reward when a path is given.

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::Context;
use capture::agent_view::{draw_lidar, stack_picture};
use capture::sequence::SequenceWriter;
use capture::{CaptureMethod, Frame, FrameSource, Lidar, Sequence, WindowCapture};
use clap::Args;
use env::observation::ObservationBuilder;
use env::{Observation, ObservationSpace, Pipeline};
use reward::{ProgressReward, ReferencePath, RewardBreakdown, Telemetry, TelemetryClient};
use serde_json::json;
use tracks::drawing::draw_text;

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
    /// Capture path: auto, xcap, shm (Linux) or gdi (Windows).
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
    /// With --live: show each frame in a window, with the lidar's beams, the speed (km/h, top
    /// left) and the reward (below it) drawn; closing the window stops.
    #[arg(long, requires = "live")]
    show: bool,
    #[command(flatten)]
    sight: SightArgs,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// What the observation is built with: flags over the config.
#[derive(Args, Debug)]
pub struct SightArgs {
    /// Overrides `pipeline`: lidar or images.
    #[arg(long)]
    pipeline: Option<Pipeline>,
    /// A reference path (`*.path.json`, from `rtrl record`): print each frame's progress
    /// reward along it (needs the frames' telemetry).
    #[arg(long, value_name = "FILE")]
    path: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct ReplayArgs {
    /// A recorded sequence folder.
    dir: PathBuf,
    /// One JSON object per frame, then a summary object.
    #[arg(long)]
    json: bool,
    /// Write the frame stack after the last frame as a PNG (images side by side, oldest left;
    /// the image pipeline).
    #[arg(long)]
    stack_png: Option<PathBuf>,
    #[command(flatten)]
    sight: SightArgs,
}

/// The observer of the envs and, with a path, the progress reward: what a policy would read
/// and earn from each frame.
struct Sight {
    observer: ObservationBuilder,
    reward: Option<ProgressReward>,
    frames: usize,
}

/// What one frame gave.
struct Sighting {
    observation: Observation,
    reward: Option<RewardBreakdown>,
    observe_us: f64,
}

impl Sight {
    fn new(args: &SightArgs, config: &Config, width: usize, height: usize) -> anyhow::Result<Self> {
        let pipeline = args.pipeline.unwrap_or(config.pipeline);
        let observer =
            ObservationBuilder::new(pipeline, &config.lidar, &config.images, width, height)?;
        let reward = match &args.path {
            Some(path) => Some(ProgressReward::new(
                &ReferencePath::load(path)?,
                config.reward.clone(),
            )),
            None => None,
        };
        Ok(Self {
            observer,
            reward,
            frames: 0,
        })
    }

    fn space(&self) -> ObservationSpace {
        self.observer.space()
    }

    /// The observation of `frame` (the first one resets the history) and its reward.
    fn see(&mut self, frame: &Frame, telemetry: Option<Telemetry>) -> anyhow::Result<Sighting> {
        let known = telemetry.unwrap_or_default();
        let started = Instant::now();
        let observation = if self.frames == 0 {
            self.observer.reset(frame, &known)?
        } else {
            self.observer.observe(frame, &known)?
        };
        let observe_us = micros(started);
        let first = self.frames == 0;
        self.frames += 1;
        let reward = match (&mut self.reward, telemetry) {
            (Some(reward), Some(telemetry)) if !first => {
                Some(reward.step(telemetry.position(), telemetry.is_finished()))
            }
            (Some(_), None) => {
                anyhow::bail!("--path needs the frames' telemetry (record with --telemetry ADDR)")
            }
            _ => None,
        };
        Ok(Sighting {
            observation,
            reward,
            observe_us,
        })
    }

    /// The newest lidar scan in pixels (lidar pipeline).
    fn lidar_pixels(&self) -> Option<Vec<f32>> {
        self.observer.newest_scan().map(|(_, scan)| scan)
    }

    /// The frame with the newest scan's beams drawn on it, or nothing (image pipeline).
    fn picture(&self, frame: &Frame, path: &Path) -> anyhow::Result<()> {
        if let Some((lidar, scan)) = self.observer.newest_scan() {
            lidar_picture(frame, lidar, &scan, path)?;
        }
        Ok(())
    }
}

/// The `rtrl check --live --show` window: what the agent sees, as it changes.
struct ShownSight {
    window: minifb::Window,
    pixels: Vec<u32>,
}

impl ShownSight {
    const TITLE: &str = "rtrl check";
    const TEXT: [u8; 4] = [255, 255, 0, 255];

    fn open(width: usize, height: usize, (x, y): (i32, i32)) -> anyhow::Result<Self> {
        let mut window =
            minifb::Window::new(Self::TITLE, width, height, minifb::WindowOptions::default())
                .map_err(|e| anyhow::anyhow!("opening the `{}` window: {e}", Self::TITLE))?;
        window.set_target_fps(0);
        window.set_position(x as isize, y as isize);
        Ok(Self {
            window,
            pixels: vec![0; width * height],
        })
    }

    /// Draws `frame` with the beams of `scan`, the speed and the reward; false once the
    /// window was closed.
    fn show(
        &mut self,
        frame: &Frame,
        scan: Option<(&Lidar, Vec<f32>)>,
        speed: Option<f64>,
        reward: Option<f64>,
    ) -> anyhow::Result<bool> {
        if !self.window.is_open() {
            return Ok(false);
        }
        let (width, height) = (frame.width() as usize, frame.height() as usize);
        let mut rgba = frame.rgba().to_vec();
        if let Some((lidar, scan)) = scan {
            draw_lidar(&mut rgba, width, height, lidar, &scan);
        }
        let figure = |value: Option<f64>| value.map_or("-".into(), |v| format!("{v:.2}"));
        draw_text(&mut rgba, width, (8, 8), 3, &figure(speed), Self::TEXT);
        draw_text(&mut rgba, width, (32, 8), 3, &figure(reward), Self::TEXT);
        for (pixel, rgba) in self.pixels.iter_mut().zip(rgba.chunks_exact(4)) {
            *pixel = u32::from_be_bytes([0, rgba[0], rgba[1], rgba[2]]);
        }
        self.window
            .update_with_buffer(&self.pixels, width, height)
            .map_err(|e| anyhow::anyhow!("drawing the `{}` window: {e}", Self::TITLE))?;
        Ok(true)
    }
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
    /// Capture path: auto, xcap, shm (Linux) or gdi (Windows).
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
    let mut sight = Sight::new(&args.sight, config, width, height)?;
    let seen = sight.see(&frame, None)?;
    if let Some(out) = &args.out {
        sight.picture(&frame, out)?;
    }
    let lidar = sight.lidar_pixels();
    if args.json {
        println!(
            "{}",
            json!({"observation": seen.observation.floats, "space": sight.space().to_string(),
                   "lidar": lidar, "width": width, "height": height,
                   "observe_us": seen.observe_us})
        );
    } else {
        println!(
            "{} ({width}×{height}): observation {} {:?} in {:.1} µs",
            path.display(),
            sight.space(),
            seen.observation.floats,
            seen.observe_us
        );
        if let Some(lidar) = lidar {
            println!("lidar (pixels): {lidar:?}");
        }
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
    let mut sight = Sight::new(&args.sight, config, width, height)?;
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("rtrl-check"));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    println!(
        "capturing `{}` ({width}×{height}) with {}: {}; pictures every {} frames in {} (Ctrl-C \
         stops)",
        args.window,
        window.method(),
        sight.space(),
        args.every,
        out.display()
    );
    let telemetry = TelemetryClient::connect(&args.telemetry)?;
    if let Err(e) = telemetry.wait_newer(0, Duration::from_secs(2)) {
        tracing::warn!("{e}; carrying on without speed");
    }
    let mut shown = args
        .show
        .then(|| {
            // Below the captured window, so that it never covers what it shows.
            let (x, y) = window.position();
            ShownSight::open(width, height, (x, y + height as i32 + 40))
        })
        .transpose()?;
    let stop = crate::stop::stop_flag()?;
    let (mut capture_us, mut observe_us) = (Vec::new(), Vec::new());
    let mut index = 0;
    while !stop.load(Ordering::Relaxed) && args.frames.is_none_or(|n| index < n) {
        let started = Instant::now();
        let frame = window.capture()?;
        capture_us.push(micros(started));
        let latest = telemetry.latest();
        let seen = sight.see(&frame, latest.map(|r| r.telemetry))?;
        observe_us.push(seen.observe_us);
        let speed = latest.map(|r| r.telemetry.speed);
        let age_ms = latest.map(|r| r.age().as_secs_f64() * 1e3);
        let reward = seen.reward.map(|r| r.total);
        if args.json {
            println!(
                "{}",
                json!({"frame": index, "observation": seen.observation.floats,
                       "lidar": sight.lidar_pixels(), "speed": speed, "reward": reward,
                       "telemetry_age_ms": age_ms, "capture_us": capture_us[index],
                       "observe_us": seen.observe_us})
            );
        } else {
            let speed = match (speed, age_ms) {
                (Some(speed), Some(age)) => format!("{speed:.1} km/h ({age:.0} ms old)"),
                _ => "no telemetry".to_owned(),
            };
            let reward = reward.map_or(String::new(), |r| format!(" | reward {r:.2}"));
            println!(
                "frame {index}: observation {:?} | speed {speed}{reward} | capture {:.2} ms, \
                 observe {:.1} µs",
                seen.observation.floats,
                capture_us[index] / 1e3,
                seen.observe_us
            );
        }
        if index % args.every.max(1) == 0 {
            sight.picture(&frame, &out.join(format!("check-{index:06}.png")))?;
        }
        if let Some(shown) = &mut shown
            && !shown.show(
                &frame,
                sight.observer.newest_scan(),
                speed.map(f64::from),
                reward,
            )?
        {
            break;
        }
        index += 1;
    }
    println!(
        "{index} frames: median capture {:.2} ms, median observe {:.1} µs",
        median(&mut capture_us) / 1e3,
        median(&mut observe_us)
    );
    Ok(())
}

pub fn replay(args: ReplayArgs, config: &Config) -> anyhow::Result<()> {
    let sequence = Sequence::open(&args.dir)?;
    let meta = sequence.meta().clone();
    let (width, height) = (meta.width as usize, meta.height as usize);
    let mut sight = Sight::new(&args.sight, config, width, height)?;
    let (mut load_us, mut observe_us) = (Vec::new(), Vec::new());
    if !args.json {
        println!(
            "{}: {} frames of {width}×{height} from {}; observation {}",
            args.dir.display(),
            meta.frames,
            meta.source,
            sight.space()
        );
    }
    let records = sequence.records().to_vec();
    let mut source = sequence.into_source();
    let mut episode_return = 0.0;
    for record in &records {
        let started = Instant::now();
        let frame = source.next_frame()?.context("sequence ended early")?;
        load_us.push(micros(started));
        let seen = sight.see(&frame, record.telemetry.map(Telemetry::from_array))?;
        observe_us.push(seen.observe_us);
        let reward = seen.reward.map(|r| r.total);
        episode_return += reward.unwrap_or(0.0);
        let stack_means: Option<Vec<f64>> = seen.observation.images.as_ref().map(|images| {
            let side = sight.space().images.expect("an image space").side;
            images
                .chunks(side * side)
                .map(|image| image.iter().map(|&v| f64::from(v)).sum::<f64>() / image.len() as f64)
                .collect()
        });
        let k = record.index;
        if args.json {
            println!(
                "{}",
                json!({"index": k, "time": record.time, "observation": seen.observation.floats,
                       "lidar": sight.lidar_pixels(), "stack_means": stack_means,
                       "reward": reward, "load_us": load_us[k], "observe_us": observe_us[k]})
            );
        } else {
            let reward = reward.map_or(String::new(), |r| format!(" reward {r:.2}"));
            println!(
                "frame {k} t={:.3}s observation {:?}{reward} | load {:.2} ms, observe {:.1} µs",
                record.time,
                seen.observation.floats,
                load_us[k] / 1e3,
                observe_us[k]
            );
        }
    }
    if let Some(path) = &args.stack_png {
        let stack = sight
            .observer
            .stack()
            .context("--stack-png draws the image pipeline's stack: add --pipeline images")?;
        let (rgba, width, height) = stack_picture(stack, 1);
        save_png(rgba, width, height, path)?;
    }
    let summary = json!({
        "frames": records.len(),
        "space": sight.space().to_string(),
        "return": sight.reward.is_some().then_some(episode_return),
        "median_load_us": median(&mut load_us),
        "median_observe_us": median(&mut observe_us),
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
    let stop = crate::stop::stop_flag()?;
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
