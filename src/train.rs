//! `rtrl train` (SAC, RTAC or DCAC on the synthetic env, or live with --live, into a run
//! folder with checkpoints and reports) and `rtrl doctor` (libtorch links and learns).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::Ordering;

use anyhow::Context;
use clap::Args;
use env::sim::reference_path;
use env::{Env, EnvKind, LiveProfile};
use learn::demonstration::prefill;
use learn::run_folder::{
    CONFIG_FILE, CONFIG_KEY, POLICY_FILE, SUMMARY_FILE, new_run_folder, run_name, write_atomically,
    write_json,
};
use learn::torch_check::{self, FitReport};
use learn::{Algorithm, EpisodeReport, LapSummary, RunLog, TrainEvent, Trainer, build_learner};
use policy::PolicyFile;

use crate::config::Config;
use crate::progress::Progress;
use crate::run::drive;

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
    env: Option<EnvKind>,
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
            new_run_folder(args.out.as_deref(), &run_name_of(config, args.live))?,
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
    config.check_delays()?;
    if args.live {
        return crate::train_live::train_live(config, &dir, args.resume.is_some());
    }
    let device = config.device.resolve().context("choosing the device")?;
    tch::manual_seed(config.seed as i64);
    let env = config.make_env(config.seed)?;
    let eval_env = config.evaluation().make_env(config.seed.wrapping_add(1))?;
    let space = env.observation_space();
    let learner = build_learner(
        &space,
        env.action_space().dim,
        config.learner.clone(),
        device,
    )?;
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
        config.learner.describe(),
        config.world_name(),
        config.train.steps,
        dir.display()
    );

    let stop = crate::stop::stop_flag()?;
    let mut log = RunLog::open(&dir, trainer.counters().env_steps)?;
    let mut progress = Progress::new(config.train.steps as u64, &log);
    progress.set_position(trainer.counters().env_steps);
    let mut failure = None;
    trainer.run(stop, |event| {
        if let Err(error) = log.record(&event) {
            failure.get_or_insert(error);
        }
        progress.show(&event, &log);
    })?;
    progress.finish();
    if let Some(error) = failure {
        return Err(anyhow::Error::new(error).context("writing the run's reports"));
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
    // Driven as `rtrl run` drives it: through the pure-Rust policy.
    let policy = PolicyFile::read(&dir.join(POLICY_FILE))?.policy;
    let mut env = config.evaluation().make_env(config.seed)?;
    let driven = drive(&mut env, &policy, config.train.final_eval_episodes, stop)?;
    if let Some(lap) = driven.stopped_during {
        println!(
            "stopped during final evaluation lap {}; the run and its policy are saved in {}",
            lap + 1,
            dir.display()
        );
        return Ok(());
    }
    let mut final_laps = driven.laps;
    for lap in &mut final_laps {
        lap.report.env_steps = counters.env_steps;
        lap.report.updates = counters.updates;
        lap.report.wall_seconds = counters.wall_seconds;
    }
    let reports: Vec<EpisodeReport> = final_laps.iter().map(|e| e.report.clone()).collect();
    log.record(&TrainEvent::Evaluation(&final_laps))?;
    let summary = LapSummary {
        first_finish_seconds: log.first_finish_seconds(),
        env_steps: counters.env_steps,
        updates: counters.updates,
        wall_seconds: counters.wall_seconds,
        ..LapSummary::new(&config.world_name(), config.limit_lap_time(), &reports)
    };
    write_json(&dir.join(SUMMARY_FILE), &summary)?;
    println!("final evaluation: {summary}");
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

/// Replays `[train] demonstrations` into the trainer's memory (a resumed run has them in its
/// checkpoint already).
fn prefill_demonstrations<E: Env>(trainer: &mut Trainer<E>, config: &Config) -> anyhow::Result<()> {
    if config.train.demonstrations.is_empty() {
        return Ok(());
    }
    let track = Arc::new(tracks::find(&config.sim.track)?);
    let path = reference_path(&track)?;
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

/// `ALGORITHM-TRACK-seedSEED` (`ALGORITHM-live-TRACK-seedSEED` live, the map's name for
/// TrackMania).
fn run_name_of(config: &Config, live: bool) -> String {
    let live_world = match config.live.profile {
        LiveProfile::Sim => format!("live-{}", config.live.track),
        LiveProfile::Trackmania => format!("tm-{}", config.live.map.as_deref().unwrap_or("map")),
    };
    let world = match config.train.env {
        _ if live => live_world.as_str(),
        EnvKind::Sim => config.sim.track.as_str(),
        EnvKind::Pendulum => "pendulum",
    };
    run_name(
        config.learner.algorithm,
        world,
        config.train.delayed,
        config.seed,
    )
}

/// Full-batch Adam steps of the libtorch learning check.
const CHECK_STEPS: usize = 600;

/// `rtrl doctor`: libtorch links, CUDA is seen, a small network learns.
pub fn doctor(config: &Config, json: bool) -> anyhow::Result<()> {
    let device = config.device.resolve().context("choosing the device")?;
    tracing::info!(?device, "fitting a 2-64-64-1 MLP with Adam");
    let seed = i64::try_from(config.seed).context("seed must be below 2^63")?;
    let report = torch_check::fit_regression(device, seed, CHECK_STEPS);
    anyhow::ensure!(
        report.final_loss.is_finite() && report.loss_reduction() > 10.0,
        "libtorch runs but did not learn: loss {:.4} → {:.4}",
        report.initial_loss,
        report.final_loss
    );
    if json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_report(&report);
    }
    Ok(())
}

fn print_report(report: &FitReport) {
    println!(
        "libtorch OK on {} (CUDA available: {}): regression loss {:.4} → {:.6} in {} Adam steps, {:.0}× smaller",
        report.device,
        report.cuda_available,
        report.initial_loss,
        report.final_loss,
        report.steps,
        report.loss_reduction()
    );
}
