//! Actions and the devices that apply them to a game.
//!
//! An action is `[gas, brake, steer] ∈ [-1, 1]³` (DESIGN.md §6). This crate maps it onto the
//! keyboard (enigo) or a virtual gamepad (vigem-client, behind `cfg(windows)`), sends only
//! changes, and releases every key and trigger on every exit path, panics included. It links
//! no libtorch and type-checks for Windows.

mod action;

pub use action::Action;
