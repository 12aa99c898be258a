//! What every way of training shares, whatever feeds it ([`Learning`]): the learner, its
//! replay memory, the counters and schedule, and the run folder's checkpoint and policy files;
//! and the update reports averaged for `updates.jsonl`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use env::{Delays, EnvError, ObservationSpace};
use policy::{InputShape, POLICY_KEY, PolicyShape};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::checkpoint::{self, CheckpointError, TensorFile};
use crate::config::{Algorithm, ConfigError, LearnerConfig, TrainConfig};
use crate::episode::Score;
use crate::learner::{Learner, UpdateReport};
use crate::memory::{ReplayMemory, Transition};
use crate::run_folder::{
    CHECKPOINT_DIR, COUNTERS_KEY, LATEST_POLICY_FILE, LEARNER_FILE, LEARNER_KEY, MEMORY_FILE,
    NEXT_CHECKPOINT_DIR, POLICY_FILE, PREVIOUS_CHECKPOINT_DIR, UpdateStats, remove_folder,
    rename_synced,
};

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
    /// A remote trainer's place in the sample feed: the feed's sequence number of the last
    /// sample batch in the memory (0: none). A resumed trainer reads on from the next one.
    #[serde(default)]
    pub feed_position: u64,
    /// The updates made by the run's first finished lap, in training or in an evaluation
    /// (none yet: `None`): where `[learner] tau_anneal_from = "first-lap"` counts from.
    #[serde(default)]
    pub first_lap: Option<u64>,
}

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error(transparent)]
    Config(#[from] ConfigError),
}

/// What every way of training shares, whatever feeds it: the learner, its replay memory, the
/// counters and schedule, and the run folder's checkpoint and policy files. [`Trainer`] feeds
/// it from an env in this process; the remote trainer from workers' samples.
pub struct Learning {
    pub(crate) learner: Box<dyn Learner>,
    pub(crate) memory: ReplayMemory,
    pub(crate) config: TrainConfig,
    pub(crate) counters: Counters,
    pub(crate) shape: PolicyShape,
    /// The run folder: checkpoints, the policy and the reports go here.
    pub(crate) dir: PathBuf,
    /// Written into every checkpoint and policy file (the caller's config, for instance).
    pub(crate) metadata: BTreeMap<String, String>,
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
    /// config's. The set is `checkpoint/`, or — where a save was cut off between its renames
    /// — the whole set it was putting in place, else the one it was replacing.
    pub fn resume(&mut self) -> Result<(), TrainError> {
        let mut newest_error = None;
        for set in [CHECKPOINT_DIR, NEXT_CHECKPOINT_DIR, PREVIOUS_CHECKPOINT_DIR] {
            let folder = self.dir.join(set);
            if set != CHECKPOINT_DIR && !folder.exists() {
                continue;
            }
            match self.resume_from(&folder) {
                Ok(()) if set == CHECKPOINT_DIR => {
                    self.keep_the_policy_files_best();
                    return Ok(());
                }
                Ok(()) => {
                    tracing::warn!(
                        "resumed from {} at env step {}: the last checkpoint was cut off",
                        folder.display(),
                        self.counters.env_steps
                    );
                    self.keep_the_policy_files_best();
                    return Ok(());
                }
                Err(error) => {
                    newest_error.get_or_insert(error);
                }
            }
        }
        Err(newest_error.expect("checkpoint/ was tried"))
    }

    /// The policy file's score as the best, where it beats the checkpoint's: an evaluation
    /// after the last checkpoint wrote it, and a resumed run must not replace it with a worse
    /// one. (The file keeps the counters it was written with.)
    fn keep_the_policy_files_best(&mut self) {
        let Ok(file) = TensorFile::read(&self.dir.join(POLICY_FILE)) else {
            return;
        };
        let Ok(written) = parse_json::<Counters>(&file, COUNTERS_KEY) else {
            return;
        };
        if let Some(best) = written.best
            && self.counters.best.is_none_or(|ours| best.beats(&ours))
        {
            self.counters.best = Some(best);
        }
    }

    /// [`Learning::resume`] from one checkpoint set.
    fn resume_from(&mut self, set: &Path) -> Result<(), TrainError> {
        let file = TensorFile::read(&set_file(set, LEARNER_FILE))?;
        let saved: LearnerConfig = parse_json(&file, LEARNER_KEY)?;
        let ours = self.learner.config();
        let shape = |c: &LearnerConfig| (c.algorithm, c.hidden.clone(), c.critics);
        if shape(&saved) != shape(ours) {
            return Err(file
                .mismatch(format!(
                    "it holds {:?} networks with hidden layers {:?} and {} critics, this config \
                     {:?} with {:?} and {}",
                    saved.algorithm,
                    saved.hidden,
                    saved.critics,
                    ours.algorithm,
                    ours.hidden,
                    ours.critics
                ))
                .into());
        }
        self.counters = parse_json(&file, COUNTERS_KEY)?;
        self.learner
            .load_state(&file.tensors)
            .map_err(|reason| file.mismatch(reason.0))?;
        let first_lap = self.counters.first_lap;
        self.learner.networks_mut().set_first_lap(first_lap);
        let memory = TensorFile::read(&set_file(set, MEMORY_FILE))?;
        self.memory
            .load_state(&memory.tensors)
            .map_err(|reason| memory.mismatch(reason.0))?;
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

    /// Stores a step in the replay memory, once [`Learning::check_delays`] accepts it.
    pub fn remember(&mut self, step: &Transition<'_>) -> Result<(), ConfigError> {
        self.check_delays(step.delays)?;
        self.memory.push(step);
        Ok(())
    }

    /// RTAC and DCAC resample the actions that a window's later states cannot show yet, which
    /// needs each step's delays and a total delay ω + α of at least one step: with none, x₁
    /// already shows a₀, and its 1-step target would be biased.
    pub fn check_delays(&self, delays: Option<Delays>) -> Result<(), ConfigError> {
        let algorithm = self.learner.config().algorithm;
        if algorithm == Algorithm::Sac {
            return Ok(());
        }
        match delays {
            Some(Delays { omega, alpha, .. }) if omega + alpha >= 1 => Ok(()),
            Some(_) => Err(ConfigError(format!(
                "{} needs a total delay of at least one step, and this world's next \
                 observation already shows the action just chosen ([sim] action_delay = 0?): \
                 use algorithm = \"sac\", or a delay of at least 1",
                algorithm.name()
            ))),
            None => Err(ConfigError(format!(
                "{} needs each step's delays, and this world does not report them",
                algorithm.name()
            ))),
        }
    }

    /// Notes that an episode (training or evaluation) finished its lap: the first such lap
    /// fixes where the targets' anneal counts from.
    pub fn lap_finished(&mut self) {
        if self.counters.first_lap.is_none() {
            let updates = self.counters.updates;
            self.counters.first_lap = Some(updates);
            self.learner.networks_mut().set_first_lap(Some(updates));
            tracing::info!("first finished lap after {updates} updates");
        }
    }

    /// Counts `steps` new env steps; once past `start_steps` with enough in memory, they owe
    /// their updates ([`TrainConfig::updates_owed`]), which are made, each reported to `on_update`.
    pub fn learn_from(
        &mut self,
        steps: u64,
        rng: &mut ChaCha8Rng,
        mut on_update: impl FnMut(UpdateReport, &Counters),
    ) {
        let first_new_step = self.counters.env_steps + 1;
        self.counters.env_steps += steps;
        if self.counters.env_steps <= self.config.start_steps as u64
            || self.memory.len() < self.learner.min_memory()
        {
            return;
        }
        self.counters.owed_updates += self
            .config
            .updates_owed(first_new_step..=self.counters.env_steps);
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
        self.write_actor(path, &self.learner.policy_state())
    }

    /// An actor of this run's shape (`state` named as the learner's `policy_state`), as a
    /// policy file: a remote worker's evaluated actor, for instance.
    pub fn write_actor(
        &self,
        path: &Path,
        state: &[(String, tch::Tensor)],
    ) -> Result<(), CheckpointError> {
        let mut metadata = self.metadata_now();
        metadata.insert(
            POLICY_KEY.into(),
            serde_json::to_string(&self.shape).expect("plain data"),
        );
        checkpoint::write(path, state, metadata)
    }

    /// Refuses networks that diverged: the first tensor of `state` (the actor's, or every
    /// network's) holding a NaN or an infinity.
    pub fn check_finite(&self, state: &[(String, tch::Tensor)]) -> Result<(), CheckpointError> {
        match state
            .iter()
            .find(|(_, tensor)| !bool::try_from(tensor.isfinite().all()).unwrap_or(false))
        {
            Some((name, _)) => Err(CheckpointError::Diverged(
                name.clone(),
                self.counters.updates,
            )),
            None => Ok(()),
        }
    }

    /// Writes the checkpoint: the latest actor, learner and memory as one set, written whole
    /// into `checkpoint.next/` and then renamed to `checkpoint/`, so that a crash at any
    /// point leaves a whole set to resume from.
    pub fn save(&self) -> Result<(), CheckpointError> {
        self.check_finite(&self.learner.state())?;
        let [set, next, previous] = [CHECKPOINT_DIR, NEXT_CHECKPOINT_DIR, PREVIOUS_CHECKPOINT_DIR]
            .map(|name| self.dir.join(name));
        remove_folder(&next)?;
        self.write_set(&next)?;
        remove_folder(&previous)?;
        if set.exists() {
            rename_synced(&set, &previous)?;
        }
        rename_synced(&next, &set)?;
        Ok(remove_folder(&previous)?)
    }

    /// The latest actor, learner and memory into the folder `set`, each file atomically.
    fn write_set(&self, set: &Path) -> Result<(), CheckpointError> {
        self.write_policy(&set_file(set, LATEST_POLICY_FILE))?;
        let metadata = self.metadata_now();
        let mut learner_metadata = metadata.clone();
        learner_metadata.insert(
            LEARNER_KEY.into(),
            serde_json::to_string(self.learner.config()).expect("plain data"),
        );
        checkpoint::write(
            &set_file(set, LEARNER_FILE),
            &self.learner.state(),
            learner_metadata,
        )?;
        checkpoint::write(&set_file(set, MEMORY_FILE), &self.memory.state(), metadata)
    }
}

/// The file of a checkpoint set named like `file` (`checkpoint/NAME`) in the folder `set`.
fn set_file(set: &Path, file: &str) -> PathBuf {
    set.join(Path::new(file).file_name().expect("a file name"))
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::AnnealOrigin;
    use crate::sac::Sac;
    use env::Observation;
    use rand::SeedableRng;
    use tch::Device;

    /// A SAC learning on 3 floats whose targets stand still (τ = 0) until the first lap and
    /// copy the critics (τ = 1) from the first update after it.
    fn learning(dir: &Path) -> Learning {
        let space = ObservationSpace::floats(&[("x", 3)]);
        let config = LearnerConfig {
            hidden: vec![8],
            batch_size: 4,
            tau: 0.0,
            tau_final: Some(1.0),
            tau_anneal_updates: [1, 1],
            tau_anneal_from: AnnealOrigin::FirstLap,
            ..LearnerConfig::default()
        };
        let sac = Sac::new(InputShape::from(&space), 1, config, Device::Cpu).unwrap();
        // One update a step, so that steps and updates count alike.
        let train = TrainConfig {
            start_steps: 0,
            updates_per_step: 1.0,
            ..TrainConfig::default()
        };
        Learning::new(Box::new(sac), &space, 1, train, dir, BTreeMap::new())
    }

    /// Pushes `steps` transitions and makes their updates.
    fn learn(learning: &mut Learning, steps: usize, rng: &mut ChaCha8Rng) {
        let observation = Observation {
            floats: vec![0.1, 0.2, 0.3],
            images: None,
        };
        for _ in 0..steps {
            learning
                .remember(&Transition {
                    observation: &observation,
                    action: &[0.5],
                    reward: 1.0,
                    next_observation: &observation,
                    terminal: false,
                    end: false,
                    delays: None,
                })
                .unwrap();
            learning.learn_from(1, rng, |_, _| {});
        }
    }

    /// Whether the targets equal the critics, variable for variable.
    fn targets_are_the_critics(learning: &Learning) -> bool {
        let state: BTreeMap<String, tch::Tensor> = learning.learner.state().into_iter().collect();
        let critics: Vec<_> = state.keys().filter(|k| k.starts_with("critic.")).collect();
        assert!(!critics.is_empty(), "{:?}", state.keys());
        critics.into_iter().all(|name| {
            let target = name.replacen("critic.", "target.", 1);
            state[name].equal(&state[&target])
        })
    }

    #[test]
    fn the_first_lap_is_kept_once_and_a_resumed_run_anneals_from_it() {
        let dir = tempfile::tempdir().unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut run = learning(dir.path());
        learn(&mut run, 5, &mut rng);
        assert!(!targets_are_the_critics(&run), "τ = 0 before any lap");
        run.lap_finished();
        learn(&mut run, 1, &mut rng);
        run.lap_finished();
        assert_eq!(
            run.counters.first_lap,
            Some(5),
            "the first lap counts, not the next"
        );
        run.save().unwrap();

        let mut resumed = learning(dir.path());
        resumed.resume().unwrap();
        assert_eq!(resumed.counters.first_lap, Some(5));
        learn(&mut resumed, 1, &mut rng);
        assert!(
            targets_are_the_critics(&resumed),
            "two updates after the lap, resumed: τ = 1"
        );
    }

    #[test]
    fn a_resumed_run_keeps_a_better_policy_written_after_its_last_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let score = |mean_return| Score {
            mean_return,
            mean_lap_time: None,
            env_steps: 0,
        };
        let mut run = learning(dir.path());
        run.counters.best = Some(score(5.0));
        run.save().unwrap();
        // An evaluation after the checkpoint beat it; then the run was killed.
        run.counters.best = Some(score(9.0));
        run.write_policy(&dir.path().join(POLICY_FILE)).unwrap();
        let mut resumed = learning(dir.path());
        resumed.resume().unwrap();
        assert_eq!(resumed.counters.best.map(|b| b.mean_return), Some(9.0));
        // A worse policy file than the checkpoint's best changes nothing.
        run.counters.best = Some(score(1.0));
        run.write_policy(&dir.path().join(POLICY_FILE)).unwrap();
        let mut resumed = learning(dir.path());
        resumed.resume().unwrap();
        assert_eq!(resumed.counters.best.map(|b| b.mean_return), Some(5.0));
    }
}
