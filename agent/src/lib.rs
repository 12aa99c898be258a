//! The learner: environments, observations, SAC/RTAC/DCAC on libtorch, replay memory,
//! checkpoints and remote training (DESIGN.md §3, §4, §7, §8).
//!
//! This is the only library crate that links libtorch (through `tch`). It uses `capture`,
//! `control`, `reward` and `tracks` for the world it learns in.

pub mod device;
pub mod env;
pub mod learn;
pub mod remote;
pub mod torch_check;
