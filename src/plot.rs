//! `rtrl plot RUN`: learning curves (returns, lap times, critic loss, entropy) as one PNG and a
//! top-down map of the run's best evaluation lap; `rtrl plot RUN…`: several runs compared.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;
use capture::Frame;
use clap::Args;
use env::DelayLaw;
use env::EnvKind;
use learn::run_folder::{
    CONFIG_FILE, EPISODES_FILE, UPDATES_FILE, limit_lap_time, read_best_lap, read_jsonl,
};
use learn::{EpisodeReport, UpdateStats};
use plotters::prelude::*;
use tracks::drawing::draw_map;
use tracks::render::Raster;

use crate::config::Config;

#[derive(Args, Debug)]
pub struct PlotArgs {
    /// Run folders of `rtrl train`: one draws its curves and best lap; several are compared
    /// (evaluation returns per algorithm, each seed thin, the mean thick).
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// Where the PNGs go [default: the run folder; for a comparison, comparison.png here]. A
    /// comparison's `--out` is a `.png` file or a folder (then FOLDER/comparison.png).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Compare runs grouped by their folder's name without its `-seedN` (an ablation's
    /// variants) instead of by algorithm.
    #[arg(long)]
    by_folder: bool,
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
    register_font()?;
    if let [run] = args.runs.as_slice() {
        let out = args.out.clone().unwrap_or_else(|| run.clone());
        plot_run(run, &out)
    } else {
        let out = comparison_file(args.out)?;
        compare(&args.runs, &out, args.by_folder)
    }
}

/// The PNG a comparison writes: `--out` itself when it names a `.png`, else
/// `--out`/comparison.png (a folder, made if missing); comparison.png here by default.
fn comparison_file(out: Option<PathBuf>) -> anyhow::Result<PathBuf> {
    const NAME: &str = "comparison.png";
    let Some(out) = out else {
        return Ok(PathBuf::from(NAME));
    };
    match out.extension() {
        Some(extension) if extension.eq_ignore_ascii_case("png") => Ok(out),
        None => {
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            Ok(out.join(NAME))
        }
        Some(_) => anyhow::bail!(
            "--out {}: a comparison is written as a .png file (or into a folder)",
            out.display()
        ),
    }
}

/// A run folder's name without its `-seedN`: `runs/huber-seed2` → `huber`.
fn variant_of(run: &Path) -> String {
    let name = run.file_name().map_or_else(
        || run.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    match name.rsplit_once("-seed") {
        Some((variant, seed)) if seed.chars().all(|c| c.is_ascii_digit()) => variant.to_owned(),
        _ => name,
    }
}

fn load_run(run: &Path) -> anyhow::Result<(Config, Vec<EpisodeReport>)> {
    let config = Config::load(&run.join(CONFIG_FILE))
        .with_context(|| format!("{} is not an rtrl run folder", run.display()))?;
    let episodes: Vec<EpisodeReport> = read_jsonl(&run.join(EPISODES_FILE))?;
    anyhow::ensure!(
        !episodes.is_empty(),
        "{} has no episodes yet",
        run.display()
    );
    Ok((config, episodes))
}

fn plot_run(run: &Path, out: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let (config, episodes) = load_run(run)?;
    let updates: Vec<UpdateStats> = read_jsonl(&run.join(UPDATES_FILE))?;
    if config.train.env != EnvKind::Sim {
        let curves = out.join("learning.png");
        draw_curves(&curves, "pendulum", None, &episodes, &updates)?;
        println!("{}", curves.display());
        return Ok(());
    }
    let track = Arc::new(tracks::find(&config.sim.track)?);
    let limit = limit_lap_time(&config.sim.track).context("the track's limit lap")?;
    let curves = out.join("learning.png");
    draw_curves(&curves, &config.sim.track, Some(limit), &episodes, &updates)?;
    println!("{}", curves.display());
    if let Some(best) = read_best_lap(run)? {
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
    limit: Option<f64>,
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
            series: [
                series(
                    "training",
                    RGBColor(150, 170, 220),
                    points(false, lap),
                    false,
                ),
                series("evaluation", BLUE, points(true, lap), false),
            ]
            .into_iter()
            .chain(limit.into_iter().flat_map(|limit| {
                [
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
                ]
            }))
            .collect(),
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

    save_panels(
        path,
        &format!("rtrl train on {track}"),
        &panels,
        (2, 2),
        max_steps,
    )
}

/// Draws `panels` in a grid under `title` and writes the PNG.
fn save_panels(
    path: &Path,
    title: &str,
    panels: &[Panel<'_>],
    grid: (usize, usize),
    max_steps: f64,
) -> anyhow::Result<()> {
    let (width, height) = (WIDTH, HEIGHT * grid.0 as u32 / 2);
    let mut rgb = vec![255u8; (3 * width * height) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (width, height)).into_drawing_area();
        root.fill(&WHITE)?;
        let root = root.titled(title, ("sans-serif", 24))?;
        for (area, panel) in root.split_evenly(grid).iter().zip(panels) {
            draw_panel(area, panel, max_steps)?;
        }
        root.present()?;
    }
    let image = image::RgbImage::from_raw(width, height, rgb).context("an RGB buffer")?;
    image
        .save(path)
        .with_context(|| format!("writing {}", path.display()))
}

/// Each algorithm's evaluation curves (env step, mean return), one per run.
type CurvesByAlgorithm = BTreeMap<String, Vec<Vec<(f64, f64)>>>;

/// Evaluation returns of several runs, grouped by env (one panel each) and algorithm — or,
/// `by_folder`, variant — (one colour each): every run thin, the mean over a group's runs
/// thick. Prints each group's last evaluation.
fn compare(runs: &[PathBuf], out: &Path, by_folder: bool) -> anyhow::Result<()> {
    let mut groups: BTreeMap<String, CurvesByAlgorithm> = BTreeMap::new();
    let mut finals: BTreeMap<(String, String), Vec<f64>> = BTreeMap::new();
    let mut max_steps = 1.0f64;
    for run in runs {
        let (config, episodes) = load_run(run)?;
        let world = match config.train.env {
            EnvKind::Sim => config.sim.track.clone(),
            EnvKind::Pendulum => "pendulum".into(),
        };
        let env = if config.train.delayed {
            format!(
                "{world}, α {}, ω {}",
                delay_range(&config.delays.action, 1),
                delay_range(&config.delays.observation, 0)
            )
        } else {
            world
        };
        let algorithm = if by_folder {
            variant_of(run)
        } else {
            format!("{:?}", config.learner.algorithm).to_uppercase()
        };
        // Mean of each evaluation's episodes, by env step.
        let mut by_step: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
        for e in episodes.iter().filter(|e| e.evaluation) {
            by_step
                .entry(e.env_steps)
                .or_default()
                .push(e.episode_return);
        }
        let curve: Vec<(f64, f64)> = by_step
            .into_iter()
            .map(|(step, returns)| {
                (
                    step as f64,
                    returns.iter().sum::<f64>() / returns.len() as f64,
                )
            })
            .collect();
        max_steps = max_steps.max(curve.last().map_or(1.0, |p| p.0));
        if let Some(&(_, last)) = curve.last() {
            finals
                .entry((env.clone(), algorithm.clone()))
                .or_default()
                .push(last);
        }
        groups
            .entry(env)
            .or_default()
            .entry(algorithm)
            .or_default()
            .push(curve);
    }
    for ((env, algorithm), returns) in &finals {
        let mean = returns.iter().sum::<f64>() / returns.len() as f64;
        let each: Vec<String> = returns.iter().map(|r| format!("{r:.1}")).collect();
        println!(
            "{env}: {algorithm} final evaluation return {mean:.1} over {} runs ({})",
            returns.len(),
            each.join(", ")
        );
    }
    // Eight colours apart, so an ablation of up to eight variants repeats none.
    let palette = [
        BLUE,
        RED,
        RGBColor(30, 150, 60),
        MAGENTA,
        RGBColor(230, 140, 0),
        RGBColor(0, 150, 170),
        RGBColor(140, 80, 30),
        BLACK,
    ];
    let light = |c: RGBColor| {
        RGBColor(
            ((u16::from(c.0) + 2 * 255) / 3) as u8,
            ((u16::from(c.1) + 2 * 255) / 3) as u8,
            ((u16::from(c.2) + 2 * 255) / 3) as u8,
        )
    };
    let titles: Vec<String> = groups
        .keys()
        .map(|env| format!("evaluation return: {env}"))
        .collect();
    let panels: Vec<Panel<'_>> = groups
        .values()
        .zip(&titles)
        .map(|(algorithms, title)| {
            let mut series = Vec::new();
            for (k, (algorithm, curves)) in algorithms.iter().enumerate() {
                let colour = palette[k % palette.len()];
                for curve in curves {
                    series.push(Series {
                        label: String::new(),
                        colour: light(colour),
                        points: curve.clone(),
                        line: true,
                    });
                }
                series.push(Series {
                    label: format!("{algorithm} (mean of {})", curves.len()),
                    colour,
                    points: mean_curve(curves),
                    line: true,
                });
            }
            Panel {
                title,
                y_label: "return",
                series,
            }
        })
        .collect();
    save_panels(
        out,
        if by_folder {
            "rtrl: evaluation returns by variant"
        } else {
            "rtrl: evaluation returns by algorithm"
        },
        &panels,
        (panels.len().max(1), 1),
        max_steps,
    )?;
    println!("{}", out.display());
    Ok(())
}

/// The steps a delay law gives, plus `offset` (an action's α is its transmission delay + 1).
fn delay_range(law: &DelayLaw, offset: usize) -> String {
    match *law {
        DelayLaw::Constant { steps } => format!("{}", steps + offset),
        DelayLaw::Uniform { low, high } => format!("{}–{}", low + offset, high + offset),
        DelayLaw::Wifi {} => format!("WiFi (+{offset})"),
    }
}

/// The pointwise mean of curves evaluated at the same steps (the shortest length wins).
fn mean_curve(curves: &[Vec<(f64, f64)>]) -> Vec<(f64, f64)> {
    let len = curves.iter().map(Vec::len).min().unwrap_or(0);
    (0..len)
        .map(|i| {
            let step = curves[0][i].0;
            let mean = curves.iter().map(|c| c[i].1).sum::<f64>() / curves.len() as f64;
            (step, mean)
        })
        .collect()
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
        if !series.label.is_empty() {
            drawn.label(&series.label).legend(move |(x, y)| {
                Rectangle::new([(x, y - 4), (x + 14, y + 4)], colour.filled())
            });
        }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_comparison_goes_to_the_png_named_or_into_the_folder_named() {
        let dir = tempfile::tempdir().unwrap();
        let png = dir.path().join("ablation.png");
        assert_eq!(comparison_file(Some(png.clone())).unwrap(), png);
        let folder = dir.path().join("plots");
        assert_eq!(
            comparison_file(Some(folder.clone())).unwrap(),
            folder.join("comparison.png")
        );
        assert!(folder.is_dir());
        let wrong = comparison_file(Some(dir.path().join("curves.txt"))).unwrap_err();
        assert!(wrong.to_string().contains("as a .png file"), "{wrong}");
        assert_eq!(
            comparison_file(None).unwrap(),
            PathBuf::from("comparison.png")
        );
    }

    #[test]
    fn a_variant_is_the_folder_name_without_its_seed() {
        assert_eq!(
            variant_of(Path::new("runs/stability/huber-seed12")),
            "huber"
        );
        assert_eq!(
            variant_of(Path::new("runs/layer-norm-seed1/")),
            "layer-norm"
        );
        // Not a seed: the whole name.
        assert_eq!(variant_of(Path::new("runs/sac-seedling")), "sac-seedling");
        assert_eq!(variant_of(Path::new("runs/baseline")), "baseline");
    }
}
