//! Learning (DESIGN.md §7): networks, replay memory, SAC and the training loop.

pub mod dcac;
pub mod memory;
pub mod model;
pub mod sac;
pub mod train;

pub use memory::{Batch, ReplayMemory};
pub use sac::{Sac, SacConfig, UpdateReport};
pub use train::{EpisodeReport, TrainConfig, evaluate, train};
