//! `rtrl train` (SAC on the synthetic env, a run folder with checkpoints and reports) and
//! `rtrl run` (drive a saved policy and print its laps).

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use agent::env::sim::demonstration;
use agent::env::{
    DelayedEnv, Env, LiveProfile, LiveRacing, LoopReport, Pendulum, RealTimeEnv, SimEnv,
};
use agent::learn::checkpoint::write_atomically;
use agent::learn::demonstration::prefill;
use agent::learn::{Algorithm, TrainEnv};
use agent::learn::{
    EpisodeReport, Evaluation, POLICY_FILE, Policy, TrainEvent, Trainer, build_learner, evaluate,
    load_policy,
};
use anyhow::Context;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use tracks::{Autopilot, CarParams, Track, World};

use crate::config::Config;

/// Metadata key of the training config in checkpoint and policy files.
pub const CONFIG_KEY: &str = "rtrl.config";
pub const EPISODES_FILE: &str = "episodes.jsonl";
pub const UPDATES_FILE: &str = "updates.jsonl";
pub const BEST_LAP_FILE: &str = "best_lap.json";
pub const SUMMARY_FILE: &str = "summary.json";
pub const CONFIG_FILE: &str = "config.toml";

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Run folder [default: runs/ALGORITHM-TRACK-seedSEED, numbered when taken].
    #[arg(long, conflicts_with = "resume")]
    out: Option<PathBuf>,
    /// Continue the run in DIR from its last checkpoint, with its config (--steps may raise
    /// the budget).
    #[arg(long, value_name = "DIR")]
    resume: Option<PathBuf>,
    /// Overrides `[train] steps`: the budget in env steps.
    #[arg(long)]
    steps: Option<usize>,
    /// Overrides `[sim] track`.
    #[arg(long)]
    track: Option<String>,
    /// Overrides `[learner] algorithm`: sac, rtac or dcac.
    #[arg(long)]
    algorithm: Option<Algorithm>,
    /// Overrides `[train] env`: sim or pendulum.
    #[arg(long)]
    env: Option<TrainEnv>,
    /// Sets `[train] delayed`: random delays from `[delays]` (DelayedEnv).
    #[arg(long)]
    delayed: bool,
    /// Train against the live game (`[live]`: the `rtrl sim` window or TrackMania) in real
    /// time, learning on a thread of its own so that updates never stall the control loop.
    #[arg(long, conflicts_with_all = ["env", "delayed"])]
    live: bool,
    /// With --live: overrides `[live] profile` (sim or trackmania).
    #[arg(long, requires = "live")]
    profile: Option<LiveProfile>,
}

#[derive(Args, Debug)]
pub struct RunArgs {
    /// A policy file (`policy.safetensors` of a run folder, or the folder).
    #[arg(long)]
    policy: PathBuf,
    /// Laps to drive.
    #[arg(long, default_value_t = 1)]
    episodes: usize,
    /// Overrides the training config's `[sim] track`.
    #[arg(long)]
    track: Option<String>,
    /// Drive the live game (this machine's `[live]` config) instead of the synthetic env.
    #[arg(long)]
    live: bool,
    /// With --live: overrides `[live] profile` (sim or trackmania).
    #[arg(long, requires = "live")]
    profile: Option<LiveProfile>,
    /// One JSON object per lap, then the summary.
    #[arg(long)]
    json: bool,
}

/// Laps driven by a fixed policy.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LapSummary {
    pub track: String,
    pub laps: usize,
    /// Mean return of the episodes.
    pub mean_return: f64,
    pub finished: usize,
    /// Mean lap time of the finished laps, seconds.
    pub mean_lap_time: Option<f64>,
    pub best_lap_time: Option<f64>,
    /// The track's limit lap time (grip-limited speed profile), seconds: synthetic tracks.
    pub limit_lap_time: Option<f64>,
    /// mean_lap_time / limit_lap_time.
    pub limit_ratio: Option<f64>,
    /// Seconds of training until the first finished episode (training runs only).
    pub first_finish_seconds: Option<f64>,
    pub env_steps: u64,
    pub updates: u64,
    pub wall_seconds: f64,
    /// The live loop's timing (live runs only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub live_loop: Option<LoopReport>,
}

impl LapSummary {
    fn new(track: &str, reports: &[EpisodeReport]) -> Self {
        let laps: Vec<f64> = reports
            .iter()
            .filter_map(|r| r.lap_time.filter(|_| r.finished))
            .collect();
        let limit_lap_time = limit_lap_time(track);
        let mean = (!laps.is_empty()).then(|| laps.iter().sum::<f64>() / laps.len() as f64);
        Self {
            track: track.into(),
            laps: reports.len(),
            mean_return: reports.iter().map(|r| r.episode_return).sum::<f64>()
                / reports.len().max(1) as f64,
            finished: laps.len(),
            mean_lap_time: mean,
            best_lap_time: laps.iter().copied().reduce(f64::min),
            limit_lap_time,
            limit_ratio: mean.zip(limit_lap_time).map(|(m, limit)| m / limit),
            ..Self::default()
        }
    }

    fn line(&self) -> String {
        let Some(mean) = self.mean_lap_time else {
            return format!(
                "{} episodes of {}, mean return {:.1}, none finished",
                self.laps, self.track, self.mean_return
            );
        };
        let laps = format!(
            "{}/{} laps of {} finished, mean {mean:.2} s, best {:.2} s",
            self.finished,
            self.laps,
            self.track,
            self.best_lap_time.unwrap_or(mean)
        );
        match self.limit_ratio.zip(self.limit_lap_time) {
            Some((ratio, limit)) => {
                format!("{laps}; mean = {ratio:.3} × the limit lap ({limit:.2} s)")
            }
            None => laps,
        }
    }
}

/// The grip-limited lap time of a synthetic track (`rtrl sim --info`); none for a game map.
pub fn limit_lap_time(track: &str) -> Option<f64> {
    let track = Arc::new(Track::find(track).ok()?);
    Some(
        Autopilot::new(&World::new(track, CarParams::default()))
            .profile()
            .lap_time,
    )
}

pub fn train(args: TrainArgs, config: &Config) -> anyhow::Result<()> {
    let (dir, mut config) = match &args.resume {
        Some(dir) => {
            let path = dir.join(CONFIG_FILE);
            (
                dir.clone(),
                Config::load(&path).context("resuming: the run's config")?,
            )
        }
        None => (
            run_folder(args.out.as_deref(), config, args.live)?,
            config.clone(),
        ),
    };
    if let Some(steps) = args.steps {
        config.train.steps = steps;
    }
    let changes_the_run =
        args.track.is_some() || args.algorithm.is_some() || args.env.is_some() || args.delayed;
    anyhow::ensure!(
        args.resume.is_none() || !changes_the_run,
        "--track, --algorithm, --env and --delayed cannot change a resumed run"
    );
    if let Some(track) = &args.track {
        config.sim.track = track.clone();
        config.live.track = track.clone();
    }
    if let Some(profile) = args.profile {
        config.live.profile = profile;
    }
    if let Some(algorithm) = args.algorithm {
        config.learner.algorithm = algorithm;
    }
    if let Some(env) = args.env {
        config.train.env = env;
    }
    config.train.delayed |= args.delayed;
    if args.live {
        return crate::train_live::train_live(config, &dir, args.resume.is_some());
    }
    let device = config.device.resolve().context("choosing the device")?;
    tch::manual_seed(config.seed as i64);
    let env = make_env(&config, config.seed)?;
    let eval_env = make_env(&evaluation_config(&config), config.seed.wrapping_add(1))?;
    let space = env.observation_space();
    let learner = build_learner(
        &space,
        env.action_space().dim,
        config.learner.clone(),
        device,
    )
    .map_err(anyhow::Error::msg)?;
    let metadata = BTreeMap::from([(CONFIG_KEY.to_string(), config.to_toml())]);
    let trainer = Trainer::new(
        env,
        eval_env,
        learner,
        config.train.clone(),
        config.seed,
        &dir,
        metadata,
    )?;
    let mut trainer = match &args.resume {
        Some(_) => trainer.resume()?,
        None => {
            // The config marks the folder as a run: written once the run can start, so that
            // a bad demonstration leaves nothing that blocks trying again.
            let mut trainer = trainer;
            prefill_demonstrations(&mut trainer, &config)?;
            write_atomically(&dir.join(CONFIG_FILE), config.to_toml().as_bytes())?;
            trainer
        }
    };
    println!(
        "rtrl train: {} on {} (observation: {space}), {} env steps on {device:?}, run folder {}",
        algorithm_name(config.learner.algorithm),
        env_name(&config),
        config.train.steps,
        dir.display()
    );

    let stop = Arc::new(AtomicBool::new(false));
    let handler_stop = stop.clone();
    ctrlc::set_handler(move || handler_stop.store(true, Ordering::Relaxed))
        .context("installing the Ctrl-C handler")?;
    let mut log = RunLog::open(&dir)?;
    let bar = progress_bar(config.train.steps as u64);
    bar.set_position(trainer.counters().env_steps);
    let mut failure = None;
    trainer.run(&stop, |event| {
        if let Err(error) = log.record(&event, &bar) {
            failure.get_or_insert(error);
        }
    })?;
    bar.finish_and_clear();
    if let Some(error) = failure {
        return Err(error.context("writing the run's reports"));
    }
    if stop.load(Ordering::Relaxed) {
        println!(
            "stopped at env step {}; checkpoint saved: continue with `rtrl train --resume {}`",
            trainer.counters().env_steps,
            dir.display()
        );
        return Ok(());
    }
    // The saved policy (the best evaluation's actor), on laps it was not chosen on.
    let counters = trainer.counters();
    let (policy, _) = load_policy(&dir.join(POLICY_FILE), device)?;
    let mut env = make_env(&evaluation_config(&config), config.seed)?;
    let mut final_laps = drive(&mut env, &policy, config.train.final_eval_episodes)?;
    for lap in &mut final_laps {
        lap.report.env_steps = counters.env_steps;
        lap.report.updates = counters.updates;
        lap.report.wall_seconds = counters.wall_seconds;
    }
    let reports: Vec<EpisodeReport> = final_laps.iter().map(|e| e.report.clone()).collect();
    log.record(&TrainEvent::Evaluation(&final_laps), &bar)?;
    let summary = LapSummary {
        first_finish_seconds: log.first_finish_seconds,
        env_steps: counters.env_steps,
        updates: counters.updates,
        wall_seconds: counters.wall_seconds,
        ..LapSummary::new(&env_name(&config), &reports)
    };
    write_atomically(
        &dir.join(SUMMARY_FILE),
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;
    println!("final evaluation: {}", summary.line());
    match summary.first_finish_seconds {
        Some(seconds) => println!("first finish after {:.1} min of training", seconds / 60.0),
        None => println!("no episode reached the finish"),
    }
    println!(
        "{} env steps, {} updates in {:.1} min. Policy: {} (drive it: rtrl run --policy {}; curves: rtrl plot {})",
        counters.env_steps,
        counters.updates,
        counters.wall_seconds / 60.0,
        dir.join(POLICY_FILE).display(),
        dir.display(),
        dir.display()
    );
    Ok(())
}

/// The bar of a training run: elapsed time, steps, and the run's line.
pub fn progress_bar(steps: u64) -> ProgressBar {
    ProgressBar::new(steps).with_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} steps  {msg}")
            .expect("a valid template")
            .progress_chars("=> "),
    )
}

/// Replays `[train] demonstrations` into the trainer's memory (a resumed run has them in its
/// checkpoint already).
fn prefill_demonstrations<E: Env>(trainer: &mut Trainer<E>, config: &Config) -> anyhow::Result<()> {
    if config.train.demonstrations.is_empty() {
        return Ok(());
    }
    let track = Arc::new(Track::find(&config.sim.track)?);
    let path = demonstration(&track)?;
    for dir in &config.train.demonstrations {
        let summary = prefill(trainer.memory_mut(), dir, &config.racing(), &path)?;
        println!(
            "pre-filled the memory with {} steps from {} (return {:.1}, {})",
            summary.steps,
            dir.display(),
            summary.episode_return,
            if summary.finished {
                "finished"
            } else {
                "not finished"
            }
        );
    }
    Ok(())
}

/// The env of the config: SimEnv (lidar or images) or the pendulum, delayed or not.
pub fn make_env(config: &Config, seed: u64) -> anyhow::Result<Box<dyn Env>> {
    let env: Box<dyn Env> = match config.train.env {
        TrainEnv::Sim => Box::new(SimEnv::new(&config.sim, &config.racing(), seed)?),
        TrainEnv::Pendulum => Box::new(Pendulum::new(PENDULUM_STEPS, seed)),
    };
    Ok(if config.train.delayed {
        Box::new(DelayedEnv::new(env, config.delays.clone(), seed)?)
    } else {
        env
    })
}

/// The config of evaluation laps: starts spread by `[train] eval_start_*`.
fn evaluation_config(config: &Config) -> Config {
    let mut evaluation = config.clone();
    evaluation.sim.start_lateral = config.train.eval_start_lateral;
    evaluation.sim.start_heading = config.train.eval_start_heading;
    evaluation
}

/// Pendulum-v1's episode length.
const PENDULUM_STEPS: usize = 200;

/// The track, or `pendulum`, and ` (delayed)`.
fn env_name(config: &Config) -> String {
    let world = match config.train.env {
        TrainEnv::Sim => config.sim.track.clone(),
        TrainEnv::Pendulum => "pendulum".into(),
    };
    if config.train.delayed {
        format!("{world} (delayed)")
    } else {
        world
    }
}

pub fn algorithm_name(algorithm: Algorithm) -> &'static str {
    match algorithm {
        Algorithm::Sac => "SAC",
        Algorithm::Rtac => "RTAC",
        Algorithm::Dcac => "DCAC",
    }
}

/// `--out`, or `runs/ALGORITHM-TRACK-seedSEED` (`runs/ALGORITHM-live-TRACK-seedSEED` live,
/// the map's name for TrackMania) with `-2`, `-3`… when taken.
fn run_folder(out: Option<&Path>, config: &Config, live: bool) -> anyhow::Result<PathBuf> {
    let live_world = match config.live.profile {
        LiveProfile::Sim => format!("live-{}", config.live.track),
        LiveProfile::Trackmania => format!("tm-{}", config.live.map.as_deref().unwrap_or("map")),
    };
    let world = match config.train.env {
        _ if live => live_world.as_str(),
        TrainEnv::Sim => config.sim.track.as_str(),
        TrainEnv::Pendulum => "pendulum",
    };
    let delayed = if config.train.delayed { "-delayed" } else { "" };
    let name = format!(
        "{}-{world}{delayed}-seed{}",
        algorithm_name(config.learner.algorithm).to_lowercase(),
        config.seed
    );
    new_run_folder(out, &name)
}

/// `out` if it holds no run yet, or `runs/NAME` with `-2`, `-3`… when taken.
pub fn new_run_folder(out: Option<&Path>, name: &str) -> anyhow::Result<PathBuf> {
    if let Some(out) = out {
        anyhow::ensure!(
            !out.join(CONFIG_FILE).exists(),
            "{} already holds a run: continue it with --resume, or choose another --out",
            out.display()
        );
        return Ok(out.into());
    }
    let base = format!("runs/{name}");
    let mut dir = PathBuf::from(&base);
    let mut k = 2;
    while dir.exists() {
        dir = PathBuf::from(format!("{base}-{k}"));
        k += 1;
    }
    Ok(dir)
}

/// The run's report files and what the progress bar shows.
pub struct RunLog {
    dir: PathBuf,
    episodes: BufWriter<File>,
    updates: BufWriter<File>,
    first_finish_seconds: Option<f64>,
    best_lap: Option<f64>,
    last_return: f64,
    updates_per_second: f64,
    /// The newest weights broadcast (remote trainer).
    weights_version: Option<u64>,
}

fn append(path: &Path) -> anyhow::Result<BufWriter<File>> {
    let file = OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))?;
    Ok(BufWriter::new(file))
}

impl RunLog {
    pub fn open(dir: &Path) -> anyhow::Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let best_lap = std::fs::read(dir.join(BEST_LAP_FILE))
            .ok()
            .and_then(|bytes| serde_json::from_slice::<BestLap>(&bytes).ok())
            .map(|lap| lap.lap_time);
        // A resumed run keeps its first finish.
        let first_finish_seconds = std::fs::read_to_string(dir.join(EPISODES_FILE))
            .unwrap_or_default()
            .lines()
            .filter_map(|line| serde_json::from_str::<EpisodeReport>(line).ok())
            .find(|report| report.finished && !report.evaluation)
            .map(|report| report.wall_seconds);
        Ok(Self {
            episodes: append(&dir.join(EPISODES_FILE))?,
            updates: append(&dir.join(UPDATES_FILE))?,
            dir: dir.into(),
            first_finish_seconds,
            best_lap,
            last_return: 0.0,
            updates_per_second: 0.0,
            weights_version: None,
        })
    }

    pub fn record(&mut self, event: &TrainEvent<'_>, bar: &ProgressBar) -> anyhow::Result<()> {
        match event {
            TrainEvent::Episode(report) => {
                writeln!(self.episodes, "{}", serde_json::to_string(report)?)?;
                self.episodes.flush()?;
                self.last_return = report.episode_return;
                if report.finished && self.first_finish_seconds.is_none() {
                    self.first_finish_seconds = Some(report.wall_seconds);
                    bar.suspend(|| {
                        println!(
                            "first finish: episode {} after {:.1} min, lap {:.2} s",
                            report.episode,
                            report.wall_seconds / 60.0,
                            report.lap_time.unwrap_or(f64::NAN)
                        )
                    });
                }
                bar.set_position(report.env_steps);
            }
            TrainEvent::Evaluation(evaluations) => {
                for evaluation in evaluations.iter() {
                    writeln!(
                        self.episodes,
                        "{}",
                        serde_json::to_string(&evaluation.report)?
                    )?;
                    let r = &evaluation.report;
                    let outcome = match (r.finished, r.lap_time) {
                        (true, Some(lap)) => format!("lap {lap:.2} s"),
                        _ => format!("{} steps without a finish", r.length),
                    };
                    bar.suspend(|| {
                        println!(
                            "evaluation at step {}: return {:.1}, {outcome}",
                            r.env_steps, r.episode_return
                        )
                    });
                }
                self.best_lap(evaluations)?;
                self.episodes.flush()?;
            }
            TrainEvent::Updates(stats) => {
                writeln!(self.updates, "{}", serde_json::to_string(stats)?)?;
                self.updates_per_second = stats.updates_per_second;
            }
            TrainEvent::Checkpoint(_) => {
                self.episodes.flush()?;
                self.updates.flush()?;
            }
            TrainEvent::BestPolicy(score) => {
                let laps = score.mean_lap_time.map_or(String::new(), |lap| {
                    format!(", every lap finished, mean {lap:.2} s")
                });
                bar.suspend(|| {
                    println!(
                        "new best policy at step {}: mean evaluation return {:.1}{laps}",
                        score.env_steps, score.mean_return
                    )
                });
            }
        }
        let weights = self
            .weights_version
            .map_or(String::new(), |v| format!("  weights v{v}"));
        bar.set_message(format!(
            "return {:.1}  best eval lap {}  {:.0} updates/s{weights}",
            self.last_return,
            self.best_lap
                .map_or("-".into(), |lap| format!("{lap:.2} s")),
            self.updates_per_second
        ));
        Ok(())
    }

    /// The remote trainer broadcast `version`.
    pub fn published(&mut self, version: u64) {
        self.weights_version = Some(version);
    }

    /// Keeps the fastest finished evaluation lap's line for `rtrl plot`.
    fn best_lap(&mut self, evaluations: &[Evaluation]) -> anyhow::Result<()> {
        for evaluation in evaluations {
            let r = &evaluation.report;
            let Some(lap) = r.lap_time.filter(|_| r.finished) else {
                continue;
            };
            if self.best_lap.is_none_or(|best| lap < best) {
                self.best_lap = Some(lap);
                let best = BestLap {
                    lap_time: lap,
                    env_steps: r.env_steps,
                    positions: evaluation.positions.iter().map(|p| [p[0], p[2]]).collect(),
                };
                write_atomically(
                    &self.dir.join(BEST_LAP_FILE),
                    serde_json::to_string(&best)?.as_bytes(),
                )?;
            }
        }
        Ok(())
    }
}

/// The fastest evaluation lap of a run: its time and the car's ground-plane line.
#[derive(Debug, Serialize, Deserialize)]
pub struct BestLap {
    pub lap_time: f64,
    pub env_steps: u64,
    /// `[x, z]` world metres, one per step.
    pub positions: Vec<[f64; 2]>,
}

/// Drives a saved policy: the observation settings are the policy's own training config; the
/// device, `[live]` and `[keyboard]` are this machine's (`--config`, flags).
pub fn run(args: RunArgs, local: &Config) -> anyhow::Result<()> {
    let path = if args.policy.is_dir() {
        args.policy.join(POLICY_FILE)
    } else {
        args.policy.clone()
    };
    let device = local.device.resolve().context("choosing the device")?;
    let (policy, file) = load_policy(&path, device)?;
    let mut config = Config::parse(file.metadata(CONFIG_KEY)?)
        .with_context(|| format!("the training config stored in {}", path.display()))?;
    if let Some(track) = &args.track {
        config.sim.track = track.clone();
    }
    let mut live = local.live.clone();
    if let Some(profile) = args.profile {
        live.profile = profile;
    }
    let (reports, live_loop) = if args.live {
        let racing = config.racing();
        let interface = LiveRacing::connect(&live, &racing, &local.keyboard)?;
        let mut env = RealTimeEnv::new(interface, racing.timing.clone())?;
        let laps = drive(&mut env, &policy, args.episodes)?;
        (laps, Some(env.benchmarks().report()))
    } else {
        let mut env = make_env(&evaluation_config(&config), config.seed)?;
        (drive(&mut env, &policy, args.episodes)?, None)
    };
    let reports: Vec<EpisodeReport> = reports.into_iter().map(|e| e.report).collect();
    print_laps(&reports, args.json)?;
    let track = match (args.live, live.profile) {
        (false, _) => env_name(&config),
        (true, LiveProfile::Sim) => live.track.clone(),
        (true, LiveProfile::Trackmania) => live.map.clone().unwrap_or_else(|| "TrackMania".into()),
    };
    let summary = LapSummary {
        live_loop,
        ..LapSummary::new(&track, &reports)
    };
    if args.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        println!("{}", summary.line());
        if let Some(live_loop) = &summary.live_loop {
            println!("live loop: {}", live_loop.line());
        }
    }
    Ok(())
}

/// `episodes` deterministic laps of `policy`, lap k from reset seed k (so `rtrl run` repeats
/// the final evaluation of `rtrl train`).
fn drive<E: Env>(env: &mut E, policy: &Policy, episodes: usize) -> anyhow::Result<Vec<Evaluation>> {
    (0..episodes)
        .map(|k| {
            let mut evaluation = evaluate(env, |o| policy.act(o), Some(k as u64))?;
            evaluation.report.episode = k as u64;
            Ok(evaluation)
        })
        .collect()
}

fn print_laps(reports: &[EpisodeReport], json: bool) -> anyhow::Result<()> {
    for report in reports {
        if json {
            println!("{}", serde_json::to_string(report)?);
        } else {
            println!(
                "lap {}: {} (return {:.1}, {} steps)",
                report.episode + 1,
                match (report.finished, report.lap_time) {
                    (true, Some(lap)) => format!("finished in {lap:.2} s"),
                    _ => "did not finish".into(),
                },
                report.episode_return,
                report.length
            );
        }
    }
    Ok(())
}
