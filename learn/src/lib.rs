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

pub mod config;
pub mod device;
pub mod episode;
pub mod run_folder;

pub use config::{Algorithm, ConfigError, LearnerConfig, TrainConfig};
pub use episode::{EpisodeReport, Evaluation, Score, evaluate};
pub use run_folder::{LapSummary, RunFolderError, RunLog, TrainEvent, UpdateStats};

#[cfg(feature = "torch")]
pub mod adam;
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
pub mod model;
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
    pub use crate::checkpoint::{CheckpointError, StateError, TensorFile};
    pub use crate::dcac::Dcac;
    pub use crate::learner::{Learner, UpdateReport};
    pub use crate::learning::{Counters, Learning, TrainError, UpdateReports};
    pub use crate::memory::{Batch, ReplayMemory, Transition, Windows};
    pub use crate::model::ObservationBatch;
    pub use crate::sac::Sac;
    pub use crate::trainer::Trainer;

    use env::ObservationSpace;
    use policy::InputShape;

    use crate::config::{Algorithm, ConfigError, LearnerConfig};

    /// Why a learner cannot be built.
    #[derive(Debug, thiserror::Error)]
    pub enum BuildError {
        #[error(transparent)]
        Config(#[from] ConfigError),
        #[error("libtorch: {0}")]
        Torch(#[from] tch::TchError),
    }

    /// The learner `config.algorithm` names, for observations of `space`.
    pub fn build_learner(
        space: &ObservationSpace,
        action_dim: usize,
        config: LearnerConfig,
        device: tch::Device,
    ) -> Result<Box<dyn Learner>, BuildError> {
        if let Some(images) = space.images
            && config.cnn.output_side(images.side).is_none()
        {
            return Err(BuildError::Config(ConfigError(format!(
                "[learner.cnn] kernels {:?} (stride 2) do not fit images of {} pixels",
                config.cnn.kernels, images.side
            ))));
        }
        Ok(match config.algorithm {
            Algorithm::Sac => Box::new(Sac::new(
                InputShape::from(space),
                action_dim,
                config,
                device,
            )?),
            Algorithm::Rtac | Algorithm::Dcac => {
                Box::new(Dcac::new(space, action_dim, config, device)?)
            }
        })
    }
}
