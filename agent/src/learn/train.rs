//! The training loop over any turn-based env: random actions first, then one SAC update per
//! environment step (or the configured ratio), evaluation episodes with the deterministic
//! policy, a report per episode.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::memory::ReplayMemory;
use super::sac::{Sac, UpdateReport};
use crate::env::{Env, EnvError};

/// `[train]` in the config.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Environment steps in all.
    pub steps: usize,
    /// Steps of uniformly random actions before the first update.
    pub start_steps: usize,
    /// Gradient updates per environment step once training has started.
    pub updates_per_step: f64,
    /// Transitions the replay memory keeps.
    pub memory_size: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            steps: 200_000,
            start_steps: 10_000,
            updates_per_step: 1.0,
            memory_size: 1_000_000,
        }
    }
}

/// How one episode went.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct EpisodeReport {
    pub episode: u64,
    /// Environment steps taken so far (training steps only).
    pub env_steps: u64,
    pub updates: u64,
    pub episode_return: f64,
    pub length: usize,
    pub lap_time: Option<f64>,
    /// Driven with the deterministic policy, not learned from.
    pub evaluation: bool,
    /// The last update's losses, once training has started.
    pub last_update: Option<UpdateReport>,
}

/// Runs one episode with the deterministic policy.
pub fn evaluate<E: Env>(
    env: &mut E,
    sac: &Sac,
    seed: Option<u64>,
) -> Result<EpisodeReport, EnvError> {
    let (mut observation, _) = env.reset(seed)?;
    let mut report = EpisodeReport {
        evaluation: true,
        ..EpisodeReport::default()
    };
    loop {
        let step = env.step(&sac.act(&observation.floats, true))?;
        report.episode_return += step.reward;
        report.length += 1;
        report.lap_time = step.info.lap_time;
        if step.done() {
            return Ok(report);
        }
        observation = step.observation;
    }
}

/// Trains `sac` on `env` for `config.steps` steps; `on_episode` hears about every episode.
pub fn train<E: Env>(
    env: &mut E,
    sac: &mut Sac,
    config: &TrainConfig,
    seed: u64,
    mut on_episode: impl FnMut(&EpisodeReport),
) -> Result<(), EnvError> {
    let space = env.observation_space();
    if space.images.is_some() {
        return Err(EnvError::Setup(
            "SAC here takes float observations; use pipeline = \"lidar\"".into(),
        ));
    }
    let action_dim = env.action_space().dim;
    let mut memory = ReplayMemory::new(config.memory_size, space.float_len(), action_dim);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut observation, _) = env.reset(Some(seed))?;
    let mut report = EpisodeReport::default();
    let mut owed_updates = 0.0;
    for step_index in 0..config.steps {
        let action: Vec<f32> = if step_index < config.start_steps {
            (0..action_dim)
                .map(|_| rng.random_range(-1.0..=1.0))
                .collect()
        } else {
            sac.act(&observation.floats, false)
        };
        let step = env.step(&action)?;
        memory.push(
            &observation.floats,
            &action,
            step.reward,
            &step.observation.floats,
            step.terminated,
        );
        report.env_steps += 1;
        report.episode_return += step.reward;
        report.length += 1;
        report.lap_time = step.info.lap_time;
        if step_index >= config.start_steps {
            owed_updates += config.updates_per_step;
            while owed_updates >= 1.0 {
                let batch = memory.sample(sac.config().batch_size, &mut rng, sac.device());
                report.last_update = Some(sac.update(&batch));
                report.updates += 1;
                owed_updates -= 1.0;
            }
        }
        observation = if step.done() {
            on_episode(&report);
            report = EpisodeReport {
                episode: report.episode + 1,
                env_steps: report.env_steps,
                updates: report.updates,
                last_update: report.last_update,
                ..EpisodeReport::default()
            };
            env.reset(None)?.0
        } else {
            step.observation
        };
    }
    Ok(())
}
