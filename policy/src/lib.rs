//! Acting from a saved policy in pure Rust, without libtorch: what `rtrl run`, the live loop
//! and remote workers drive with, and what the gaming PC's build links.
//!
//! A policy file (`policy.safetensors`, written by `learn`) holds the actor's tensors and a
//! [`PolicyShape`] (metadata [`POLICY_KEY`]): the lidar MLP, or the image CNN before it. The
//! layers are plain `f32` code — a vectorised matrix–vector product for the dense layers,
//! im2col and `matrixmultiply`'s SIMD product for the convolutions — and give the libtorch
//! actor's actions to within 1e-5.
//!
//! ```no_run
//! # fn main() -> Result<(), policy::TensorFileError> {
//! let file = policy::PolicyFile::read("runs/sac-classic-seed0/policy.safetensors".as_ref())?;
//! let observation = env::Observation {
//!     floats: vec![0.0; file.policy.shape().observation_dim],
//!     images: None,
//! };
//! let action = file.policy.act(&observation); // tanh(μ(x)), in [-1, 1]
//! # Ok(()) }
//! ```

mod actor;
mod file;
mod layers;
mod noise;
mod shape;

pub use actor::{Policy, Weights, untrained_weights};
pub use file::{PolicyFile, TensorFileError};
pub use noise::CorrelatedNoise;
pub use shape::{
    CNN_STRIDE, CnnShape, InputShape, LOG_STD_MAX, LOG_STD_MIN, POLICY_KEY, PolicyShape, ShapeError,
};
