//! Learning (DESIGN.md §7): networks, replay memory, SAC and the training loop.

pub mod adam;
pub mod checkpoint;
pub mod dcac;
pub mod memory;
pub mod model;
pub mod sac;
pub mod train;

pub use checkpoint::{CheckpointError, TensorFile};
pub use memory::{Batch, ReplayMemory};
pub use sac::{Policy, Sac, SacConfig, UpdateReport};
pub use train::{
    Counters, EpisodeReport, Evaluation, POLICY_FILE, PolicyShape, TrainConfig, TrainError,
    TrainEvent, Trainer, UpdateStats, evaluate, load_policy,
};
