//! The learner a config names: SAC, or RTAC/DCAC, for observations of a space.

use env::ObservationSpace;
use policy::InputShape;

use crate::config::{Algorithm, ConfigError, LearnerConfig};
use crate::dcac::Dcac;
use crate::learner::{BuildError, Learner};
use crate::sac::Sac;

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
