//! Actions and the devices that apply them to a game.
//!
//! An action is `[gas, brake, steer] ∈ [-1, 1]³`. This crate maps it onto the keyboard
//! (XTEST on X11, scan codes on Windows) or a virtual gamepad (vigem-client, behind
//! `cfg(windows)`), sends only changes, and releases every key and trigger on every exit path,
//! panics included. It links no libtorch and builds for Windows.

mod action;
#[cfg(windows)]
pub mod gamepad;
pub mod keyboard;

pub use action::Action;
#[cfg(windows)]
pub use gamepad::GamepadController;
pub use keyboard::{KeyboardConfig, KeyboardController};

#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    #[error("keyboard: {0} (on Linux the game needs an X11 display with the XTEST extension)")]
    Keyboard(String),
    #[error("gamepad: {0}")]
    Gamepad(String),
    #[error("[keyboard] {0}")]
    Config(String),
}

/// The real-time loop owns its controller on another thread than the one that made it.
const _: () = {
    const fn send<T: Send>() {}
    send::<KeyboardController>();
    #[cfg(windows)]
    send::<GamepadController>();
};

/// Something that drives the game. Implementations release everything when dropped.
pub trait Controller {
    /// Puts the controls in the state of `action` (sending only what changed).
    fn apply(&mut self, action: Action) -> Result<(), ControlError>;
    /// Lets go of everything.
    fn release_all(&mut self) -> Result<(), ControlError>;
    /// Respawns the car (a tap held long enough for the game to see it).
    fn respawn(&mut self) -> Result<(), ControlError>;
}
