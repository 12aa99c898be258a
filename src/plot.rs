//! `rtrl plot RUN`: learning curves (returns, lap times, critic loss, entropy) as one PNG and a
//! top-down map of the run's best evaluation lap.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use agent::learn::{EpisodeReport, UpdateStats};
use anyhow::Context;
use capture::Frame;
use clap::Args;
use plotters::prelude::*;
use tracks::picture::draw_map;
use tracks::render::Raster;
use tracks::{Autopilot, CarParams, Track, World};

use crate::config::Config;
use crate::train::{BEST_LAP_FILE, BestLap, EPISODES_FILE, UPDATES_FILE};

#[derive(Args, Debug)]
pub struct PlotArgs {
    /// The run folder of `rtrl train`.
    run: PathBuf,
    /// Where the PNGs go [default: the run folder].
    #[arg(long)]
    out: Option<PathBuf>,
}

const WIDTH: u32 = 1200;
const HEIGHT: u32 = 800;
/// Where fonts for the labels are looked for, after `RTRL_FONT`.
const FONTS: [&str; 4] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "C:\\Windows\\Fonts\\arial.ttf",
];

pub fn run(args: PlotArgs) -> anyhow::Result<()> {
    let out = args.out.clone().unwrap_or_else(|| args.run.clone());
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let config = Config::load(&args.run.join("config.toml"))
        .with_context(|| format!("{} is not an rtrl run folder", args.run.display()))?;
    let episodes: Vec<EpisodeReport> = read_jsonl(&args.run.join(EPISODES_FILE))?;
    let updates: Vec<UpdateStats> = read_jsonl(&args.run.join(UPDATES_FILE))?;
    anyhow::ensure!(
        !episodes.is_empty(),
        "{} has no episodes yet",
        args.run.display()
    );
    register_font()?;
    let track = Arc::new(Track::find(&config.sim.track)?);
    let limit = Autopilot::new(&World::new(track.clone(), CarParams::default()))
        .profile()
        .lap_time;
    let curves = out.join("learning.png");
    draw_curves(&curves, &config.sim.track, limit, &episodes, &updates)?;
    println!("{}", curves.display());
    if let Ok(bytes) = std::fs::read(args.run.join(BEST_LAP_FILE)) {
        let best: BestLap = serde_json::from_slice(&bytes)
            .with_context(|| format!("{} does not parse", BEST_LAP_FILE))?;
        let (rgba, height) = draw_map(&track, &Raster::new(&track), &best.positions, 800);
        let map = out.join("best_lap.png");
        Frame::from_rgba(800, height as u32, rgba, std::time::Instant::now())?.save_png(&map)?;
        println!(
            "{} (lap {:.2} s at env step {})",
            map.display(),
            best.lap_time,
            best.env_steps
        );
    }
    Ok(())
}

fn read_jsonl<T: serde::de::DeserializeOwned>(path: &Path) -> anyhow::Result<Vec<T>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, line)| !line.trim().is_empty())
        .map(|(k, line)| {
            serde_json::from_str(line).with_context(|| format!("{} line {}", path.display(), k + 1))
        })
        .collect()
}

fn register_font() -> anyhow::Result<()> {
    let candidates = std::env::var("RTRL_FONT")
        .ok()
        .into_iter()
        .chain(FONTS.iter().map(|s| s.to_string()));
    for path in candidates {
        if let Ok(bytes) = std::fs::read(&path) {
            // plotters keeps fonts for the whole process.
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                return Ok(());
            }
        }
    }
    anyhow::bail!(
        "rtrl plot needs a TrueType font for its labels: install fonts-dejavu-core (Debian) or \
         set RTRL_FONT=FILE.ttf"
    )
}

/// One panel: a title, x = env steps, the given series (points or lines).
struct Panel<'a> {
    title: &'a str,
    y_label: &'a str,
    series: Vec<Series>,
}

struct Series {
    label: String,
    colour: RGBColor,
    points: Vec<(f64, f64)>,
    line: bool,
}

fn draw_curves(
    path: &Path,
    track: &str,
    limit: f64,
    episodes: &[EpisodeReport],
    updates: &[UpdateStats],
) -> anyhow::Result<()> {
    let points = |evaluation: bool, value: fn(&EpisodeReport) -> Option<f64>| -> Vec<(f64, f64)> {
        episodes
            .iter()
            .filter(|e| e.evaluation == evaluation)
            .filter_map(|e| value(e).map(|v| (e.env_steps as f64, v)))
            .collect()
    };
    let lap = |e: &EpisodeReport| e.lap_time.filter(|_| e.finished);
    let max_steps = episodes.iter().map(|e| e.env_steps).max().unwrap_or(1) as f64;
    let series = |label: &str, colour, points, line| Series {
        label: label.into(),
        colour,
        points,
        line,
    };
    let from_updates = |value: fn(&UpdateStats) -> f64| -> Vec<(f64, f64)> {
        updates
            .iter()
            .map(|u| (u.env_steps as f64, value(u)))
            .collect()
    };
    let panels = [
        Panel {
            title: "episode return",
            y_label: "return",
            series: vec![
                series(
                    "training",
                    RGBColor(150, 170, 220),
                    points(false, |e| Some(e.episode_return)),
                    false,
                ),
                series(
                    "evaluation",
                    BLUE,
                    points(true, |e| Some(e.episode_return)),
                    true,
                ),
            ],
        },
        Panel {
            title: "lap time of finished laps",
            y_label: "seconds",
            series: vec![
                series(
                    "training",
                    RGBColor(150, 170, 220),
                    points(false, lap),
                    false,
                ),
                series("evaluation", BLUE, points(true, lap), false),
                series(
                    &format!("limit lap {limit:.2} s"),
                    RED,
                    vec![(0.0, limit), (max_steps, limit)],
                    true,
                ),
                series(
                    "1.25 × limit",
                    RGBColor(240, 150, 60),
                    vec![(0.0, 1.25 * limit), (max_steps, 1.25 * limit)],
                    true,
                ),
            ],
        },
        Panel {
            title: "critic loss (mean per report)",
            y_label: "loss",
            series: vec![series(
                "critic",
                BLACK,
                from_updates(|u| u.critic_loss),
                true,
            )],
        },
        Panel {
            title: "policy entropy and α",
            y_label: "",
            series: vec![
                series("entropy", GREEN, from_updates(|u| u.entropy), true),
                series("α × 10", MAGENTA, from_updates(|u| 10.0 * u.alpha), true),
            ],
        },
    ];

    let mut rgb = vec![255u8; (3 * WIDTH * HEIGHT) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (WIDTH, HEIGHT)).into_drawing_area();
        root.fill(&WHITE)?;
        let root = root.titled(&format!("rtrl train on {track}"), ("sans-serif", 24))?;
        for (area, panel) in root.split_evenly((2, 2)).iter().zip(&panels) {
            draw_panel(area, panel, max_steps)?;
        }
        root.present()?;
    }
    let image = image::RgbImage::from_raw(WIDTH, HEIGHT, rgb).context("an RGB buffer")?;
    image
        .save(path)
        .with_context(|| format!("writing {}", path.display()))
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    panel: &Panel<'_>,
    max_steps: f64,
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    let values = panel
        .series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.1));
    let (low, high) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    let (low, high) = if low.is_finite() {
        let pad = ((high - low) * 0.05).max(1e-3);
        (low - pad, high + pad)
    } else {
        (0.0, 1.0)
    };
    let mut chart = ChartBuilder::on(area)
        .caption(panel.title, ("sans-serif", 18))
        .margin(8)
        .x_label_area_size(36)
        .y_label_area_size(56)
        .build_cartesian_2d(0.0..max_steps.max(1.0), low..high)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    chart
        .configure_mesh()
        .x_desc("env steps")
        .y_desc(panel.y_label)
        .label_style(("sans-serif", 13))
        .draw()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    for series in &panel.series {
        let colour = series.colour;
        let drawn = if series.line {
            chart
                .draw_series(LineSeries::new(
                    series.points.iter().copied(),
                    colour.stroke_width(2),
                ))
                .map_err(|e| anyhow::anyhow!("{e}"))?
        } else {
            chart
                .draw_series(
                    series
                        .points
                        .iter()
                        .map(|&p| Circle::new(p, 2, colour.filled())),
                )
                .map_err(|e| anyhow::anyhow!("{e}"))?
        };
        drawn
            .label(&series.label)
            .legend(move |(x, y)| Rectangle::new([(x, y - 4), (x + 14, y + 4)], colour.filled()));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(())
}
