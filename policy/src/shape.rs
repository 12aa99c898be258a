//! What a policy's networks read and how they are built: the input, the CNN, and the shape a
//! policy file stores to rebuild its actor.

use env::{ImageShape, ObservationSpace};
use serde::{Deserialize, Serialize};

/// Metadata key of a policy file: its [`PolicyShape`] as JSON.
pub const POLICY_KEY: &str = "rtrl.policy";

/// A policy shape that cannot be built, or tensors that do not fit it.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct ShapeError(pub String);

/// Bounds of the actor's log standard deviation. The lower one is −5 (as CleanRL's SAC), not
/// the reference implementation's −20: on the racing task a fixed small α let the policy's
/// entropy fall to −9, it stopped exploring, and once it had learned to stop it never tried
/// to drive again.
pub const LOG_STD_MIN: f32 = -5.0;
pub const LOG_STD_MAX: f32 = 2.0;

/// What a network reads: a float vector and, for the image pipeline, a stack of grey images.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct InputShape {
    pub floats: usize,
    pub images: Option<ImageShape>,
}

impl InputShape {
    /// A float vector alone.
    pub fn floats(floats: usize) -> Self {
        Self {
            floats,
            images: None,
        }
    }
}

impl From<&ObservationSpace> for InputShape {
    fn from(space: &ObservationSpace) -> Self {
        Self {
            floats: space.float_len(),
            images: space.images,
        }
    }
}

/// The convolutions over an image stack: channels and kernel sizes, each layer of stride 2
/// and followed by a ReLU.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CnnShape {
    pub channels: Vec<i64>,
    pub kernels: Vec<i64>,
}

impl Default for CnnShape {
    /// The reference game system's CNN: 64/64/128/128 channels, kernels 8/4/4/4.
    fn default() -> Self {
        Self {
            channels: vec![64, 64, 128, 128],
            kernels: vec![8, 4, 4, 4],
        }
    }
}

/// The stride of every convolution.
pub const CNN_STRIDE: usize = 2;

impl CnnShape {
    pub fn validate(&self) -> Result<(), ShapeError> {
        if self.channels.is_empty()
            || self.channels.len() != self.kernels.len()
            || self.channels.iter().chain(&self.kernels).any(|&v| v <= 0)
        {
            return Err(ShapeError(format!(
                "[learner.cnn] needs as many positive channels as kernels (channels {:?}, kernels {:?})",
                self.channels, self.kernels
            )));
        }
        Ok(())
    }

    /// Side of the last feature map for images of `side` pixels, if every layer fits.
    pub fn output_side(&self, side: usize) -> Option<i64> {
        self.kernels.iter().try_fold(side as i64, |side, &kernel| {
            (side >= kernel).then_some((side - kernel) / CNN_STRIDE as i64 + 1)
        })
    }
}

/// What a policy file needs to rebuild its actor (metadata [`POLICY_KEY`]).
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
    pub fn input(&self) -> InputShape {
        InputShape {
            floats: self.observation_dim,
            images: self.images,
        }
    }

    /// Whether the actor reads what an env whose observations are `input` and actions
    /// `action_dim` long gives and takes; the error names both sides.
    pub fn check_fits(&self, input: &InputShape, action_dim: usize) -> Result<(), ShapeError> {
        if (self.observation_dim, self.images, self.action_dim)
            == (input.floats, input.images, action_dim)
        {
            return Ok(());
        }
        Err(ShapeError(format!(
            "the policy reads {} observation floats and images {:?} and makes {} actions; this \
             env gives {} floats and images {:?} and takes {}",
            self.observation_dim,
            self.images,
            self.action_dim,
            input.floats,
            input.images,
            action_dim
        )))
    }

    /// The largest actor built from a shape: 50 million parameters (200 MB of f32; rtrl's
    /// default lidar actor has 88 thousand, its CNN actor 1.4 million).
    pub const MAX_PARAMETERS: usize = 50_000_000;

    /// The shape's own consistency — a valid CNN that fits its images, positive widths — and
    /// its size: every dimension within bounds no actor needs to pass, and at most
    /// [`Self::MAX_PARAMETERS`] parameters, checked before anything is allocated.
    pub fn validate(&self) -> Result<(), ShapeError> {
        let within = |value: i64, most: i64| (1..=most).contains(&value);
        let bounded = within(self.observation_dim as i64, 1 << 20)
            && within(self.action_dim as i64, 256)
            && self.hidden.len() <= 16
            && self.cnn.channels.len() <= 16
            && self.cnn.channels.iter().all(|&c| within(c, 4096))
            && self.cnn.kernels.iter().all(|&k| within(k, 64))
            && self
                .images
                .is_none_or(|i| within(i.depth as i64, 64) && within(i.side as i64, 1024));
        if !bounded {
            return Err(ShapeError(format!(
                "an actor of {} floats, images {:?}, {} actions, hidden {:?} and CNN {:?} / {:?} \
                 is out of bounds",
                self.observation_dim,
                self.images,
                self.action_dim,
                self.hidden,
                self.cnn.channels,
                self.cnn.kernels
            )));
        }
        self.cnn.validate()?;
        if let Some(images) = self.images
            && self.cnn.output_side(images.side).is_none()
        {
            return Err(ShapeError(format!(
                "its CNN (kernels {:?}) does not fit its {}-pixel images",
                self.cnn.kernels, images.side
            )));
        }
        if self
            .hidden
            .iter()
            .any(|&width| !(1..=1 << 16).contains(&width))
        {
            return Err(ShapeError(format!(
                "hidden widths {:?} must lie in 1 … 65536",
                self.hidden
            )));
        }
        let parameters = crate::actor::parameters(self);
        if parameters > Self::MAX_PARAMETERS {
            return Err(ShapeError(format!(
                "an actor of hidden {:?} has {parameters} parameters, more than {}",
                self.hidden,
                Self::MAX_PARAMETERS
            )));
        }
        Ok(())
    }
}
