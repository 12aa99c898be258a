//! Learning (SAC, RTAC and DCAC on libtorch), the replay memory, checkpoints, and the run
//! folder's format.
//!
//! With the `torch` feature (the default) this is the only crate that links libtorch
//! (through `tch`). Without it, it is what the play side reads of a run: the learning configs
//! ([`LearnerConfig`], [`TrainConfig`]), episodes and their scores ([`episode`]) and the run
//! folder ([`run_folder`]).
//!
//! The route of one SAC update, file by file: [`trainer`] (the local loop: act, step, push)
//! → [`learning`] (`learn_from`: when an update is owed) → [`sac`] (`update`: the target, the
//! critics' and the actor's losses, written as the equations) over [`memory`] (`sample`) and
//! [`model`] (the networks) with [`adam`] (the optimiser step).

pub mod allocator;
pub mod config;
pub mod device;
pub mod episode;
pub mod run_folder;
pub mod tensorboard;

pub use config::{Algorithm, ConfigError, LearnerConfig, TrainConfig};
pub use episode::{
    EpisodeReport, Evaluation, EvaluationSummary, LoopFigures, Score, evaluate, evaluate_until,
};
pub use run_folder::{LapSummary, RunFolderError, RunLog, TrainEvent, UpdateStats};

#[cfg(feature = "torch")]
pub mod adam;
#[cfg(feature = "torch")]
mod algorithms;
#[cfg(feature = "torch")]
pub mod checkpoint;
#[cfg(feature = "torch")]
pub mod dcac;
#[cfg(feature = "torch")]
pub mod demonstration;
#[cfg(feature = "torch")]
pub mod learner;
#[cfg(feature = "torch")]
pub mod learning;
#[cfg(feature = "torch")]
pub mod memory;
#[cfg(feature = "torch")]
mod mlp_sac;
#[cfg(feature = "torch")]
pub mod model;
#[cfg(feature = "torch")]
pub mod phases;
#[cfg(feature = "torch")]
pub mod sac;
#[cfg(feature = "torch")]
pub mod torch_check;
#[cfg(feature = "torch")]
pub mod trainer;

#[cfg(feature = "torch")]
pub use torch::*;

/// The libtorch side's curated names.
#[cfg(feature = "torch")]
mod torch {
    pub use crate::algorithms::build_learner;
    pub use crate::checkpoint::{CheckpointError, StateError, TensorFile};
    pub use crate::dcac::Dcac;
    pub use crate::learner::{BuildError, Learner, UpdateReport};
    pub use crate::learning::{Counters, Learning, TrainError, UpdateReports};
    pub use crate::memory::{Batch, ReplayMemory, Transition, Windows};
    pub use crate::model::ObservationBatch;
    pub use crate::phases::PhaseClock;
    pub use crate::sac::Sac;
    pub use crate::trainer::Trainer;
}
