//! Learning (DESIGN.md §7): networks, replay memory, SAC, RTAC and DCAC, checkpoints and the
//! training loop.

pub mod adam;
pub mod checkpoint;
pub mod dcac;
pub mod demonstration;
pub mod learner;
pub mod memory;
pub mod model;
pub mod sac;
pub mod train;

pub use checkpoint::{CheckpointError, TensorFile};
pub use dcac::Dcac;
pub use learner::{Algorithm, Learner, LearnerConfig, Policy, UpdateReport};
pub use memory::{Batch, ReplayMemory, Transition, Windows};
pub use model::{CnnShape, InputShape, Observations};
pub use sac::Sac;
pub use train::{
    Counters, EpisodeReport, Evaluation, Learning, POLICY_FILE, PolicyShape, Score, TrainConfig,
    TrainEnv, TrainError, TrainEvent, Trainer, UpdateReports, UpdateStats, evaluate, load_policy,
};

use crate::env::ObservationSpace;

/// The learner `config.algorithm` names, for observations of `space`.
pub fn build_learner(
    space: &ObservationSpace,
    action_dim: usize,
    config: LearnerConfig,
    device: tch::Device,
) -> Result<Box<dyn Learner>, String> {
    if let Some(images) = space.images
        && config.cnn.output_side(images.side).is_none()
    {
        return Err(format!(
            "[learner.cnn] kernels {:?} (stride 2) do not fit images of {} pixels",
            config.cnn.kernels, images.side
        ));
    }
    Ok(match config.algorithm {
        Algorithm::Sac => Box::new(
            Sac::new(InputShape::from(space), action_dim, config, device)
                .map_err(|e| e.to_string())?,
        ),
        Algorithm::Rtac | Algorithm::Dcac => {
            Box::new(Dcac::new(space, action_dim, config, device)?)
        }
    })
}
