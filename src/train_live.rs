//! `rtrl train --live`: training against the live game in real time. The pieces of remote
//! training in one process, linked by channels (no broker): the trainer on a thread of its own
//! (updates never stall the control loop), and a worker driving the live window on this thread.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;
use env::{Env, LiveRacing, RealTimeEnv};
use learn::Counters;
use learn::run_folder::{LIVE_FILE, LiveRun, POLICY_FILE, write_json};
use remote::trainer::TrainerSettings;
use remote::{RemoteTrainer, WorkerEvent, WorkerSettings, in_process, worker};

use crate::config::Config;
use crate::trainer::{run_trainer, start_learning};

/// Raises the stop flag when dropped, unwinding included.
struct RaiseOnDrop(&'static AtomicBool);

impl Drop for RaiseOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

pub fn train_live(config: Config, dir: &Path, resume: bool) -> anyhow::Result<()> {
    let racing = config.racing();
    let interface = LiveRacing::connect(&config.live, &racing, &config.keyboard)?;
    let mut env = RealTimeEnv::new(interface, racing.timing.clone())?;
    let (space, action_dim) = (env.observation_space(), env.action_space().dim);
    // One libtorch thread: the control loop's inference and the updates share the cores.
    tch::set_num_threads(1);
    let (worker_link, trainer_link) = in_process(16);
    let stop = crate::stop::stop_flag()?;

    let device = config.device.resolve().context("choosing the device")?;
    println!(
        "rtrl train --live: {} on the {:?} window (observation: {space}), {} steps at {:.0} Hz \
         on {device:?}, run folder {}",
        config.learner.describe(),
        config.live.window_title(),
        config.train.steps,
        1.0 / racing.timing.time_step,
        dir.display()
    );
    let settings = TrainerSettings {
        name: "trainer".into(),
        config: config.remote.clone(),
        seed: config.seed,
    };
    let trainer = {
        let (dir, config) = (dir.to_owned(), config.clone());
        std::thread::Builder::new()
            .name("rtrl-trainer".into())
            .spawn(move || {
                // Done, failed or panicked: the worker stops driving.
                let _stop_the_worker = RaiseOnDrop(stop);
                (|| -> anyhow::Result<Counters> {
                    let (learning, _) = start_learning(&config, &dir, resume, &space, action_dim)?;
                    let mut trainer = RemoteTrainer::new(learning, settings);
                    run_trainer(&mut trainer, trainer_link, stop, &dir)?;
                    Ok(trainer.learning().counters().clone())
                })()
            })
            .context("starting the trainer thread")?
    };
    let settings = WorkerSettings {
        name: "live".into(),
        config: config.remote.clone(),
        seed: config.seed,
        max_rate: None,
        episodes: None,
        verify_samples: cfg!(debug_assertions),
        exploration_correlation: config.train.exploration_correlation,
    };
    let driven = worker::run(&mut env, &settings, worker_link, stop, |event| {
        if let WorkerEvent::Dropped { steps, total } = event {
            tracing::warn!(
                steps,
                total,
                "the trainer is behind: dropped the oldest samples"
            );
        }
    });
    stop.store(true, Ordering::Relaxed);
    // Every key up before the trainer's final checkpoint (the worker let go unless it failed).
    if let Err(error) = env.pause() {
        tracing::warn!(%error, "letting go of the controls");
    }
    let counters = trainer
        .join()
        .map_err(|_| anyhow::anyhow!("the trainer thread panicked"))??;
    let report = driven?;

    let live_loop = env.benchmarks().report();
    let live = LiveRun {
        live_loop: live_loop.clone(),
        worker: &report,
        observe: env.interface().timings().report(),
    };
    write_json(&dir.join(LIVE_FILE), &live)?;
    println!("live loop: {}", live_loop.line());
    println!(
        "{} episodes, {} steps driven; {} samples learnt, {} updates in {:.1} min. Policy: {} \
         (drive it: rtrl run --live --policy {})",
        report.episodes,
        report.steps,
        counters.env_steps,
        counters.updates,
        counters.wall_seconds / 60.0,
        dir.join(POLICY_FILE).display(),
        dir.display()
    );
    if live_loop.timeouts > 0 {
        tracing::warn!(
            timeouts = live_loop.timeouts,
            "time steps timed out: the machine could not keep the rate (see \
             docs/trackmania.md, \"time step timed out\")"
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_trainer_thread_that_panics_still_stops_the_worker() {
        static STOP: AtomicBool = AtomicBool::new(false);
        let trainer = std::thread::spawn(|| {
            let _stop_the_worker = RaiseOnDrop(&STOP);
            panic!("a bug in the trainer");
        });
        assert!(trainer.join().is_err(), "the thread panicked");
        assert!(STOP.load(Ordering::Relaxed), "the worker was told to stop");
    }
}
