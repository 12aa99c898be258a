//! `rtrl trainer`: learns from the samples of remote workers and broadcasts the policy back;
//! what `rtrl train --live` runs on a thread of its own.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use anyhow::Context;
use clap::Args;
use env::ObservationSpace;
use learn::run_folder::{CONFIG_FILE, CONFIG_KEY, new_run_folder, write_atomically};
use learn::{Learning, RunLog, build_learner};
use remote::trainer::{TrainerEvent, TrainerSettings};
use remote::{Credentials, RemoteTrainer, Role, TrainerLink};

use crate::config::Config;
use crate::progress::Progress;
use crate::remote::ConnectionArgs;

#[derive(Args, Debug)]
pub struct TrainerArgs {
    /// The NATS server, host:port (overrides `[remote] server`).
    #[arg(long)]
    server: Option<String>,
    /// Run folder [default: runs/remote-ALGORITHM-seedSEED, numbered when taken].
    #[arg(long, conflicts_with = "resume")]
    out: Option<PathBuf>,
    /// Continue the run in DIR from its last checkpoint, with its config.
    #[arg(long, value_name = "DIR")]
    resume: Option<PathBuf>,
    /// Overrides `[train] steps`: samples to learn from.
    #[arg(long)]
    steps: Option<usize>,
    #[command(flatten)]
    connection: ConnectionArgs,
}

pub fn trainer(args: TrainerArgs, config: &Config) -> anyhow::Result<()> {
    // Where the server is and how to reach it are this machine's, not the run's.
    let mut remote = config.remote.clone();
    let (dir, mut config) = match &args.resume {
        Some(dir) => (
            dir.clone(),
            Config::load(&dir.join(CONFIG_FILE)).context("resuming: the run's config")?,
        ),
        None => {
            let name = format!(
                "remote-{}-seed{}",
                config.learner.algorithm.name().to_lowercase(),
                config.seed
            );
            (new_run_folder(args.out.as_deref(), &name)?, config.clone())
        }
    };
    args.connection.apply(&mut remote);
    if let Some(server) = &args.server {
        remote.server = server.clone();
    }
    if let Some(steps) = args.steps {
        config.train.steps = steps;
    }
    let credentials = Credentials::load(&remote, Role::Trainer, args.connection.insecure)?;
    let env = config.make_env(config.seed)?;
    let (space, action_dim) = (env.observation_space(), env.action_space().dim);
    drop(env);
    let (learning, device) =
        start_learning(&config, &dir, args.resume.is_some(), &space, action_dim)?;
    println!(
        "rtrl trainer: {} (observation: {space}) on {device:?}, {} samples through the server \
         at {}, run folder {}",
        config.learner.describe(),
        config.train.steps,
        remote.server,
        dir.display()
    );
    let link = TrainerLink::Nats {
        server: remote.server.clone(),
        credentials: Box::new(credentials),
    };
    let settings = TrainerSettings {
        name: format!("trainer-{}", std::process::id()),
        config: remote,
        seed: config.seed,
    };
    let mut trainer = RemoteTrainer::new(learning, settings);
    let stop = crate::stop::stop_flag()?;
    run_trainer(&mut trainer, link, stop, &dir)?;
    let counters = trainer.learning().counters();
    println!(
        "{} samples, {} updates in {:.1} min; policy {} (drive it: rtrl run --policy {})",
        counters.env_steps,
        counters.updates,
        counters.wall_seconds / 60.0,
        dir.join(learn::run_folder::POLICY_FILE).display(),
        dir.display()
    );
    Ok(())
}

/// The learning of the run in `dir` for observations of `space`, and its device: resumed from
/// its checkpoint, or new (the run's config written).
pub fn start_learning(
    config: &Config,
    dir: &Path,
    resume: bool,
    space: &ObservationSpace,
    action_dim: usize,
) -> anyhow::Result<(Learning, tch::Device)> {
    let device = config.device.resolve().context("choosing the device")?;
    tch::manual_seed(config.seed as i64);
    let learner = build_learner(space, action_dim, config.learner.clone(), device)?;
    let metadata = BTreeMap::from([(CONFIG_KEY.to_string(), config.to_toml())]);
    let mut learning = Learning::new(
        learner,
        space,
        action_dim,
        config.train.clone(),
        dir,
        metadata,
    );
    if resume {
        learning.resume()?;
    } else {
        write_atomically(&dir.join(CONFIG_FILE), config.to_toml().as_bytes())?;
    }
    Ok((learning, device))
}

/// Learns from the samples of `link` to the run's budget (or `stop`), its events into the run's
/// reports and a progress bar.
pub fn run_trainer(
    trainer: &mut RemoteTrainer,
    link: TrainerLink,
    stop: &AtomicBool,
    dir: &Path,
) -> anyhow::Result<()> {
    let mut log = RunLog::open(dir, trainer.learning().counters().env_steps)?;
    let mut progress = Progress::new(trainer.learning().config().steps as u64, &log);
    progress.set_position(trainer.learning().counters().env_steps);
    let mut failure = None;
    trainer.run(link, stop, |event| match event {
        TrainerEvent::Train(event) => {
            if let Err(error) = log.record(&event) {
                failure.get_or_insert(error);
            }
            progress.show(&event, &log);
        }
        TrainerEvent::Published(version) => progress.published(version),
        TrainerEvent::Rejected { worker, reason } => {
            progress.suspend(|| tracing::warn!(worker, "discarded a sample batch: {reason}"))
        }
        TrainerEvent::Connected => progress.println("connected to the server again"),
        TrainerEvent::Disconnected(reason) => {
            progress.println(&format!("server away ({reason}): waiting for it"))
        }
    })?;
    progress.finish();
    match failure {
        Some(error) => Err(anyhow::Error::new(error).context("writing the run's reports")),
        None => Ok(()),
    }
}
