//! The training loop over any turn-based env in this process: random actions first, then
//! updates (SAC, RTAC or DCAC) at the configured ratio per environment step, evaluation
//! episodes with the deterministic policy, checkpoints, and a report per episode and per N
//! updates.
//!
//! Every training episode k starts from seeds derived from (seed, k) — the env's reset, the
//! sampling generator and libtorch's — so a run resumed from a checkpoint taken between episodes
//! repeats exactly what the uninterrupted run would have done, on CPU.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use env::{Env, EnvError, episode_seed};
use policy::CorrelatedNoise;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::checkpoint::CheckpointError;
use crate::config::TrainConfig;
use crate::episode::{EpisodeReport, Evaluation, Score, evaluate};
use crate::learner::{Learner, UpdateReport};
use crate::learning::{Counters, Learning, TrainError, UpdateReports};
use crate::memory::{ReplayMemory, Transition};
use crate::run_folder::{POLICY_FILE, TrainEvent};

/// Seeds of evaluation episodes start here, above every training episode's
/// ([`episode_seed`]).
const EVAL_SEED: u64 = env::EPISODE_SEEDS;
/// Mixed into an episode's seed for the stream of its correlated exploration noise.
const EXPLORATION_STREAM: u64 = 0x6e6f_6973_6500_0000;

/// Training in one process: a [`Learning`] fed by an env, evaluated on a second one.
pub struct Trainer<E: Env> {
    env: E,
    eval_env: E,
    learning: Learning,
    seed: u64,
}

impl<E: Env> Trainer<E> {
    pub fn new(
        env: E,
        eval_env: E,
        learner: Box<dyn Learner>,
        config: TrainConfig,
        seed: u64,
        dir: &Path,
        metadata: BTreeMap<String, String>,
    ) -> Result<Self, TrainError> {
        let space = env.observation_space();
        let action_dim = env.action_space().dim;
        Ok(Self {
            learning: Learning::new(learner, &space, action_dim, config, dir, metadata),
            env,
            eval_env,
            seed,
        })
    }

    /// Loads the run saved in this trainer's folder to continue it ([`Learning::resume`]).
    pub fn resume(mut self) -> Result<Self, TrainError> {
        self.learning.resume()?;
        Ok(self)
    }

    pub fn learner(&self) -> &dyn Learner {
        self.learning.learner()
    }

    pub fn counters(&self) -> &Counters {
        self.learning.counters()
    }

    pub fn config(&self) -> &TrainConfig {
        self.learning.config()
    }

    /// The replay memory, to pre-fill (demonstrations) before [`Trainer::run`].
    pub fn memory_mut(&mut self) -> &mut ReplayMemory {
        self.learning.memory_mut()
    }

    pub fn memory(&self) -> &ReplayMemory {
        self.learning.memory()
    }

    pub fn save(&self) -> Result<(), CheckpointError> {
        self.learning.save()
    }

    /// Trains until the budget is reached or `stop` is raised; checkpoints on the way and at
    /// the end. `on_event` hears about episodes, evaluations, update reports and checkpoints.
    pub fn run(
        &mut self,
        stop: &AtomicBool,
        mut on_event: impl FnMut(TrainEvent<'_>),
    ) -> Result<(), TrainError> {
        let session = Instant::now();
        let wall_before = self.counters().wall_seconds;
        let mut reports = UpdateReports::new(self.counters(), self.config().report_every);
        while self.counters().env_steps < self.config().steps as u64
            && !stop.load(Ordering::Relaxed)
        {
            let report = self.train_episode(
                stop,
                |update, counters| {
                    if let Some(stats) = reports.add(update, counters) {
                        on_event(TrainEvent::Updates(&stats));
                    }
                },
                session,
                wall_before,
            )?;
            on_event(TrainEvent::Episode(&report));
            if report.finished {
                self.learning.lap_finished();
            }
            let (counters, config) = (&mut self.learning.counters, &self.learning.config);
            if counters.env_steps >= counters.next_eval {
                counters.next_eval += config.eval_every as u64;
                let evaluations = self.evaluate(self.config().eval_episodes)?;
                on_event(TrainEvent::Evaluation(&evaluations));
                if evaluations.iter().any(|e| e.report.finished) {
                    self.learning.lap_finished();
                }
                let score = Score::of(&evaluations, self.counters().env_steps);
                if self.counters().best.is_none_or(|best| score.beats(&best)) {
                    self.learning.counters.best = Some(score);
                    self.learning
                        .write_policy(&self.learning.dir.join(POLICY_FILE))?;
                    on_event(TrainEvent::BestPolicy(&score));
                }
            }
            let (counters, config) = (&mut self.learning.counters, &self.learning.config);
            if counters.env_steps >= counters.next_checkpoint {
                counters.next_checkpoint += config.checkpoint_every as u64;
                self.save()?;
                on_event(TrainEvent::Checkpoint(&self.learning.dir));
            }
        }
        self.save()?;
        if self.counters().best.is_none() {
            self.learning
                .write_policy(&self.learning.dir.join(POLICY_FILE))?;
        }
        on_event(TrainEvent::Checkpoint(&self.learning.dir));
        Ok(())
    }

    /// One training episode from a seeded reset; `on_update` hears about every update.
    fn train_episode(
        &mut self,
        stop: &AtomicBool,
        mut on_update: impl FnMut(UpdateReport, &Counters),
        session: Instant,
        wall_before: f64,
    ) -> Result<EpisodeReport, TrainError> {
        let learning = &mut self.learning;
        let episode = learning.counters.episodes;
        learning.counters.episodes += 1;
        let seed = episode_seed(self.seed, episode);
        tch::manual_seed(seed as i64);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let action_dim = self.env.action_space().dim;
        // Correlated exploration draws from its own stream: the updates' draws stay as they are.
        let correlation = learning.config.exploration_correlation;
        let mut noise = (correlation > 0.0).then(|| {
            let rng = ChaCha8Rng::seed_from_u64(seed ^ EXPLORATION_STREAM);
            (CorrelatedNoise::new(action_dim, correlation), rng)
        });
        let (mut observation, _) = self.env.reset(Some(seed))?;
        let mut report = EpisodeReport {
            episode,
            ..EpisodeReport::default()
        };
        loop {
            let exploring = learning.counters.env_steps < learning.config.start_steps as u64;
            let action: Vec<f32> = if exploring {
                (0..action_dim)
                    .map(|_| rng.random_range(-1.0..=1.0))
                    .collect()
            } else if let Some((noise, rng)) = &mut noise {
                learning
                    .learner
                    .act_with_noise(&observation, noise.next(rng))
            } else {
                learning.learner.act(&observation, false)
            };
            let step = self.env.step(&action)?;
            learning.remember(&Transition {
                observation: &observation,
                action: &action,
                reward: step.reward,
                next_observation: &step.observation,
                terminal: step.terminated,
                end: step.done(),
                delays: step.info.delays,
            })?;
            report.episode_return += step.reward;
            report.length += 1;
            report.lap_time = step.info.lap_time;
            report.finished = step.info.end == Some(reward::EpisodeEnd::Finished);
            learning.learn_from(1, &mut rng, |update, counters| {
                let mut counters = counters.clone();
                counters.wall_seconds = wall_before + session.elapsed().as_secs_f64();
                on_update(update, &counters)
            });
            if step.done() || stop.load(Ordering::Relaxed) {
                break;
            }
            observation = step.observation;
        }
        learning.counters.wall_seconds = wall_before + session.elapsed().as_secs_f64();
        report.env_steps = learning.counters.env_steps;
        report.updates = learning.counters.updates;
        report.wall_seconds = learning.counters.wall_seconds;
        Ok(report)
    }

    /// `episodes` deterministic episodes on the evaluation env, seeded apart from training.
    pub fn evaluate(&mut self, episodes: usize) -> Result<Vec<Evaluation>, EnvError> {
        (0..episodes as u64)
            .map(|k| {
                let learner = &self.learning.learner;
                let mut evaluation = evaluate(
                    &mut self.eval_env,
                    |observation| learner.act(observation, true),
                    Some(EVAL_SEED + k),
                )?;
                let report = &mut evaluation.report;
                let counters = &self.learning.counters;
                report.episode = k;
                report.env_steps = counters.env_steps;
                report.updates = counters.updates;
                report.wall_seconds = counters.wall_seconds;
                Ok(evaluation)
            })
            .collect()
    }
}
