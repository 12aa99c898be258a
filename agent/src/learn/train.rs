//! The training loop over any turn-based env: random actions first, then updates (SAC, RTAC or
//! DCAC) at the
//! configured ratio per environment step, evaluation episodes with the deterministic policy,
//! checkpoints, and a report per episode and per N updates.
//!
//! Every training episode k starts from seeds derived from (seed, k) — the env's reset, the
//! sampling generator and libtorch's — so a run resumed from a checkpoint taken between episodes
//! repeats exactly what the uninterrupted run would have done, on CPU.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::Device;

use super::checkpoint::{self, CheckpointError, TensorFile};
use super::learner::{Learner, LearnerConfig, Policy, UpdateReport};
use super::memory::{ReplayMemory, Transition};
use super::model::{Architecture, CnnShape, InputShape};
use crate::env::{Env, EnvError, ImageShape, Observation, ObservationSpace};

/// The env `rtrl train` learns in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum TrainEnv {
    /// The synthetic racing world (`[sim]`).
    #[default]
    Sim,
    /// Gym's Pendulum-v1, 200-step episodes: the quick check of an algorithm.
    Pendulum,
}

impl std::str::FromStr for TrainEnv {
    type Err = String;
    fn from_str(name: &str) -> Result<Self, String> {
        match name {
            "sim" => Ok(Self::Sim),
            "pendulum" => Ok(Self::Pendulum),
            _ => Err(format!("unknown env `{name}`: use sim or pendulum")),
        }
    }
}

/// `[train]` in the config.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub env: TrainEnv,
    /// Wrap the env in DelayedEnv with the `[delays]` laws (for RTAC and DCAC).
    pub delayed: bool,
    /// The budget: training ends with the episode during which this many env steps are reached.
    pub steps: usize,
    /// Steps of uniformly random actions before the first update (the paper's 10,000 is
    /// twice what the synthetic track needs).
    pub start_steps: usize,
    /// Gradient updates per environment step once training has started.
    pub updates_per_step: f64,
    /// Transitions the replay memory keeps.
    pub memory_size: usize,
    /// Env steps between evaluations (taken at the next episode end).
    pub eval_every: usize,
    /// Deterministic episodes per evaluation; the best evaluation's actor is the run's policy.
    pub eval_episodes: usize,
    /// Deterministic episodes of the final evaluation of the saved policy.
    pub final_eval_episodes: usize,
    /// Largest sideways offset (metres) and heading error (degrees) of the seeded starts of
    /// evaluation laps on the synthetic track (and of `rtrl run`), so that they differ.
    pub eval_start_lateral: f64,
    pub eval_start_heading: f64,
    /// Env steps between checkpoints (taken at the next episode end; also at the end).
    pub checkpoint_every: usize,
    /// Updates averaged into one line of `updates.jsonl`.
    pub report_every: usize,
    /// Recorded drives (sequence folders with telemetry, from `rtrl record --sim --frames` or
    /// `rtrl capture --telemetry`) replayed into the replay memory before a run starts.
    pub demonstrations: Vec<PathBuf>,
}

impl TrainConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.memory_size == 0 || self.report_every == 0 {
            return Err("[train] memory_size and report_every must be positive".into());
        }
        if !(self.updates_per_step >= 0.0 && self.updates_per_step.is_finite()) {
            return Err(format!(
                "[train] updates_per_step = {} must be a number ≥ 0",
                self.updates_per_step
            ));
        }
        if self.eval_every == 0 || self.checkpoint_every == 0 {
            return Err("[train] eval_every and checkpoint_every must be positive".into());
        }
        if !self.demonstrations.is_empty() && (self.env != TrainEnv::Sim || self.delayed) {
            return Err(
                "[train] demonstrations are recorded drives of the racing env: they need \
                 env = \"sim\" and no delays (a recording does not know its delays)"
                    .into(),
            );
        }
        Ok(())
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            env: TrainEnv::Sim,
            delayed: false,
            steps: 60_000,
            start_steps: 5_000,
            updates_per_step: 1.0,
            memory_size: 1_000_000,
            eval_every: 5_000,
            eval_episodes: 5,
            final_eval_episodes: 10,
            eval_start_lateral: 1.0,
            eval_start_heading: 5.0,
            checkpoint_every: 25_000,
            report_every: 1_000,
            demonstrations: Vec::new(),
        }
    }
}

/// How one episode went.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeReport {
    pub episode: u64,
    /// Training env steps taken so far (at the end of this episode).
    pub env_steps: u64,
    pub updates: u64,
    pub episode_return: f64,
    pub length: usize,
    /// Reached the finish (racing envs).
    pub finished: bool,
    pub lap_time: Option<f64>,
    /// Driven with the deterministic policy, not learned from.
    pub evaluation: bool,
    /// Seconds of training (all sessions of a resumed run) when the episode ended.
    pub wall_seconds: f64,
    /// The remote worker that drove it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub worker: Option<String>,
}

/// An episode driven by a fixed policy, with the positions it went through (racing envs).
#[derive(Clone, Debug, Default)]
pub struct Evaluation {
    pub report: EpisodeReport,
    pub positions: Vec<[f64; 3]>,
}

/// Runs one episode choosing actions with `act`.
pub fn evaluate<E: Env>(
    env: &mut E,
    mut act: impl FnMut(&Observation) -> Vec<f32>,
    seed: Option<u64>,
) -> Result<Evaluation, EnvError> {
    let (mut observation, info) = env.reset(seed)?;
    let mut evaluation = Evaluation {
        report: EpisodeReport {
            evaluation: true,
            ..EpisodeReport::default()
        },
        positions: info.position.into_iter().collect(),
    };
    loop {
        let step = env.step(&act(&observation))?;
        let report = &mut evaluation.report;
        report.episode_return += step.reward;
        report.length += 1;
        report.lap_time = step.info.lap_time;
        report.finished = step.info.end == Some(reward::EpisodeEnd::Finished);
        evaluation.positions.extend(step.info.position);
        if step.done() {
            return Ok(evaluation);
        }
        observation = step.observation;
    }
}

/// The mean of the updates since the last report, with the rates since then.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateStats {
    pub updates: u64,
    pub env_steps: u64,
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub alpha: f64,
    pub entropy: f64,
    pub updates_per_second: f64,
    pub env_steps_per_second: f64,
    pub wall_seconds: f64,
}

/// Progress counters, saved in checkpoints.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Counters {
    pub env_steps: u64,
    pub updates: u64,
    /// Training episodes begun.
    pub episodes: u64,
    /// Fraction of an update owed by `updates_per_step` < 1.
    pub owed_updates: f64,
    pub wall_seconds: f64,
    pub next_eval: u64,
    pub next_checkpoint: u64,
    /// The best evaluation so far, whose actor is the run's policy file.
    pub best: Option<Score>,
}

/// How good an evaluation was: its mean return, then (racing) its mean lap time when every
/// lap finished.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Score {
    pub mean_return: f64,
    pub mean_lap_time: Option<f64>,
    pub env_steps: u64,
}

impl Score {
    pub fn of(evaluations: &[Evaluation], env_steps: u64) -> Self {
        let n = evaluations.len().max(1) as f64;
        let laps: Vec<f64> = evaluations
            .iter()
            .filter_map(|e| e.report.lap_time.filter(|_| e.report.finished))
            .collect();
        Self {
            mean_return: evaluations
                .iter()
                .map(|e| e.report.episode_return)
                .sum::<f64>()
                / n,
            mean_lap_time: (!laps.is_empty() && laps.len() == evaluations.len())
                .then(|| laps.iter().sum::<f64>() / laps.len() as f64),
            env_steps,
        }
    }

    /// A higher mean return (by more than 0.1 %), or the same with faster laps.
    pub fn beats(&self, other: &Score) -> bool {
        let margin = 1e-3 * other.mean_return.abs().max(1.0);
        if (self.mean_return - other.mean_return).abs() > margin {
            return self.mean_return > other.mean_return;
        }
        match (self.mean_lap_time, other.mean_lap_time) {
            (Some(ours), Some(theirs)) => ours < theirs,
            (Some(_), None) => true,
            _ => false,
        }
    }
}

/// What the loop tells its caller.
pub enum TrainEvent<'a> {
    Episode(&'a EpisodeReport),
    Evaluation(&'a [Evaluation]),
    Updates(&'a UpdateStats),
    Checkpoint(&'a Path),
    /// A better evaluation: its actor is now the run's policy file.
    BestPolicy(&'a Score),
}

/// The run folder's files: the best evaluated policy, the checkpoint (latest learner, memory
/// and actor).
pub const POLICY_FILE: &str = "policy.safetensors";
const LATEST_POLICY_FILE: &str = "checkpoint/policy.safetensors";
const LEARNER_FILE: &str = "checkpoint/learner.safetensors";
const MEMORY_FILE: &str = "checkpoint/memory.safetensors";
const COUNTERS_KEY: &str = "rtrl.counters";
const LEARNER_KEY: &str = "rtrl.learner";
/// Metadata of a policy file: `PolicyShape` as JSON.
pub const POLICY_KEY: &str = "rtrl.policy";
/// Seeds of evaluation episodes start here (training episodes use small ones).
const EVAL_SEED: u64 = 1 << 40;

/// What a policy file needs to rebuild its actor.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyShape {
    pub observation_dim: usize,
    /// The image stack it reads (image pipeline).
    #[serde(default)]
    pub images: Option<ImageShape>,
    pub action_dim: usize,
    pub hidden: Vec<i64>,
    #[serde(default)]
    pub cnn: CnnShape,
}

impl PolicyShape {
    pub fn architecture(&self) -> Architecture {
        Architecture {
            input: InputShape {
                floats: self.observation_dim,
                images: self.images,
            },
            hidden: self.hidden.clone(),
            cnn: self.cnn.clone(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
}

/// The seed of everything random in training episode `episode` (SplitMix64 of the pair).
fn episode_seed(seed: u64, episode: u64) -> u64 {
    let mut z = seed ^ episode.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    (z ^ (z >> 31)) & (EVAL_SEED - 1)
}

/// What every way of training shares, whatever feeds it: the learner, its replay memory, the
/// counters and schedule, and the run folder's checkpoint and policy files. [`Trainer`] feeds
/// it from an env in this process; the remote trainer from workers' samples.
pub struct Learning {
    learner: Box<dyn Learner>,
    memory: ReplayMemory,
    config: TrainConfig,
    counters: Counters,
    shape: PolicyShape,
    /// The run folder: checkpoints, the policy and the reports go here.
    dir: PathBuf,
    /// Written into every checkpoint and policy file (the caller's config, for instance).
    metadata: BTreeMap<String, String>,
}

impl Learning {
    /// A new run in `dir` for observations of `space` and actions of `action_dim`.
    pub fn new(
        learner: Box<dyn Learner>,
        space: &ObservationSpace,
        action_dim: usize,
        config: TrainConfig,
        dir: &Path,
        metadata: BTreeMap<String, String>,
    ) -> Self {
        let memory = ReplayMemory::new(config.memory_size, InputShape::from(space), action_dim);
        let counters = Counters {
            next_eval: config.eval_every as u64,
            next_checkpoint: config.checkpoint_every as u64,
            ..Counters::default()
        };
        let shape = PolicyShape {
            observation_dim: space.float_len(),
            images: space.images,
            action_dim,
            hidden: learner.config().hidden.clone(),
            cnn: learner.config().cnn.clone(),
        };
        Self {
            learner,
            memory,
            config,
            counters,
            shape,
            dir: dir.into(),
            metadata,
        }
    }

    /// Loads the run saved in this folder (its learner, memory and counters) to continue it;
    /// the learner must have the saved run's shapes. The budget and schedule stay this
    /// config's.
    pub fn resume(&mut self) -> Result<(), TrainError> {
        let file = TensorFile::read(&self.dir.join(LEARNER_FILE))?;
        let saved: LearnerConfig = parse_json(&file, LEARNER_KEY)?;
        let ours = self.learner.config();
        if (saved.algorithm, &saved.hidden) != (ours.algorithm, &ours.hidden) {
            return Err(file
                .mismatch(format!(
                    "it holds {:?} networks with hidden layers {:?}, this config {:?} with {:?}",
                    saved.algorithm, saved.hidden, ours.algorithm, ours.hidden
                ))
                .into());
        }
        self.counters = parse_json(&file, COUNTERS_KEY)?;
        self.learner
            .load_state(&file.tensors)
            .map_err(|reason| file.mismatch(reason))?;
        let memory = TensorFile::read(&self.dir.join(MEMORY_FILE))?;
        self.memory
            .load_state(&memory.tensors)
            .map_err(|reason| memory.mismatch(reason))?;
        let memory_counters: Counters = parse_json(&memory, COUNTERS_KEY)?;
        if memory_counters != self.counters {
            return Err(memory
                .mismatch(format!(
                    "saved at env step {}, the learner at {}: the checkpoint is from two runs",
                    memory_counters.env_steps, self.counters.env_steps
                ))
                .into());
        }
        Ok(())
    }

    pub fn learner(&self) -> &dyn Learner {
        self.learner.as_ref()
    }

    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    pub fn counters_mut(&mut self) -> &mut Counters {
        &mut self.counters
    }

    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    pub fn memory(&self) -> &ReplayMemory {
        &self.memory
    }

    pub fn memory_mut(&mut self) -> &mut ReplayMemory {
        &mut self.memory
    }

    /// What the policy files of this run hold.
    pub fn policy_shape(&self) -> &PolicyShape {
        &self.shape
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Counts `steps` new env steps; once past `start_steps` with enough in memory, they owe
    /// `updates_per_step` updates each, which are made, each reported to `on_update`.
    pub fn learn_from(
        &mut self,
        steps: u64,
        rng: &mut ChaCha8Rng,
        mut on_update: impl FnMut(UpdateReport, &Counters),
    ) {
        self.counters.env_steps += steps;
        if self.counters.env_steps <= self.config.start_steps as u64
            || self.memory.len() < self.learner.min_memory()
        {
            return;
        }
        self.counters.owed_updates += self.config.updates_per_step * steps as f64;
        while self.counters.owed_updates >= 1.0 {
            let update = self.learner.update(&self.memory, rng);
            self.counters.updates += 1;
            self.counters.owed_updates -= 1.0;
            on_update(update, &self.counters);
        }
    }

    fn metadata_now(&self) -> BTreeMap<String, String> {
        let mut metadata = self.metadata.clone();
        let counters = serde_json::to_string(&self.counters).expect("plain data");
        metadata.insert(COUNTERS_KEY.into(), counters);
        metadata
    }

    /// The current actor, with its shape, as a policy file.
    pub fn write_policy(&self, path: &Path) -> Result<(), CheckpointError> {
        let mut metadata = self.metadata_now();
        metadata.insert(
            POLICY_KEY.into(),
            serde_json::to_string(&self.shape).expect("plain data"),
        );
        checkpoint::write(path, &self.learner.policy_state(), metadata)
    }

    /// Writes the checkpoint: the latest actor, learner and memory, each atomically.
    pub fn save(&self) -> Result<(), CheckpointError> {
        self.write_policy(&self.dir.join(LATEST_POLICY_FILE))?;
        let metadata = self.metadata_now();
        let mut learner_metadata = metadata.clone();
        learner_metadata.insert(
            LEARNER_KEY.into(),
            serde_json::to_string(self.learner.config()).expect("plain data"),
        );
        checkpoint::write(
            &self.dir.join(LEARNER_FILE),
            &self.learner.state(),
            learner_metadata,
        )?;
        checkpoint::write(&self.dir.join(MEMORY_FILE), &self.memory.state(), metadata)
    }
}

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
            let (counters, config) = (&mut self.learning.counters, &self.learning.config);
            if counters.env_steps >= counters.next_eval {
                counters.next_eval += config.eval_every as u64;
                let evaluations = self.evaluate(self.config().eval_episodes)?;
                on_event(TrainEvent::Evaluation(&evaluations));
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
    ) -> Result<EpisodeReport, EnvError> {
        let learning = &mut self.learning;
        let episode = learning.counters.episodes;
        learning.counters.episodes += 1;
        let seed = episode_seed(self.seed, episode);
        tch::manual_seed(seed as i64);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let action_dim = self.env.action_space().dim;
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
            } else {
                learning.learner.act(&observation, false)
            };
            let step = self.env.step(&action)?;
            learning.memory.push(&Transition {
                observation: &observation,
                action: &action,
                reward: step.reward,
                next_observation: &step.observation,
                terminal: step.terminated,
                end: step.done(),
                delays: step.info.delays,
            });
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

/// The actor of a policy file written by a training run, and the file's metadata.
pub fn load_policy(path: &Path, device: Device) -> Result<(Policy, TensorFile), CheckpointError> {
    let file = TensorFile::read(path)?;
    let shape: PolicyShape = parse_json(&file, POLICY_KEY)?;
    shape
        .cnn
        .validate()
        .map_err(|reason| file.mismatch(reason))?;
    if let Some(images) = shape.images
        && shape.cnn.output_side(images.side).is_none()
    {
        return Err(file.mismatch(format!(
            "its CNN (kernels {:?}) does not fit its {}-pixel images",
            shape.cnn.kernels, images.side
        )));
    }
    let policy = Policy::new(
        &shape.architecture(),
        shape.action_dim,
        &file.tensors,
        device,
    )
    .map_err(|reason| file.mismatch(reason))?;
    Ok((policy, file))
}

/// A metadata entry parsed from JSON, or a clear error.
pub fn parse_json<T: serde::de::DeserializeOwned>(
    file: &TensorFile,
    key: &str,
) -> Result<T, CheckpointError> {
    serde_json::from_str(file.metadata(key)?)
        .map_err(|e| file.mismatch(format!("its `{key}` entry does not parse: {e}")))
}

/// Update reports averaged `every` at a time, with the rates since the last mean.
pub struct UpdateReports {
    pending: Vec<UpdateReport>,
    every: usize,
    since: (Instant, u64, u64),
}

impl UpdateReports {
    pub fn new(counters: &Counters, every: usize) -> Self {
        Self {
            pending: Vec::new(),
            every: every.max(1),
            since: (Instant::now(), counters.updates, counters.env_steps),
        }
    }

    /// Adds one update's report; every `every` reports, their mean.
    pub fn add(&mut self, report: UpdateReport, counters: &Counters) -> Option<UpdateStats> {
        self.pending.push(report);
        if self.pending.len() < self.every {
            return None;
        }
        let reports = std::mem::take(&mut self.pending);
        let n = reports.len() as f64;
        let mean = |f: fn(&UpdateReport) -> f64| reports.iter().map(f).sum::<f64>() / n;
        let seconds = self.since.0.elapsed().as_secs_f64().max(1e-9);
        let stats = UpdateStats {
            updates: counters.updates,
            env_steps: counters.env_steps,
            critic_loss: mean(|r| r.critic_loss),
            actor_loss: mean(|r| r.actor_loss),
            alpha: mean(|r| r.alpha),
            entropy: mean(|r| r.entropy),
            updates_per_second: (counters.updates - self.since.1) as f64 / seconds,
            env_steps_per_second: (counters.env_steps - self.since.2) as f64 / seconds,
            wall_seconds: counters.wall_seconds,
        };
        self.since = (Instant::now(), counters.updates, counters.env_steps);
        Some(stats)
    }
}
