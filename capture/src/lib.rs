//! Frames: everything that turns the game's picture into what the policy sees.
//!
//! This crate owns the [`Frame`] type (RGBA pixels and the instant they were captured) and, as
//! the observation pipeline lands, window capture, recorded sequences, the pixel lidar and frame
//! stacks (DESIGN.md §5). It links no libtorch and type-checks for Windows.

mod frame;

pub use frame::{Frame, FrameError};
