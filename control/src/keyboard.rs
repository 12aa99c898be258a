//! The keyboard as a controller: gas held while gas > 0, brake while brake > 0,
//! right while steer > 0.5, left while steer < −0.5; only key changes are sent; every key is
//! released when the controller is dropped, panics included.
//!
//! Keys go out as the platform's games read them: XTEST key events on X11 (enigo), hardware
//! scan codes through `SendInput` on Windows — games that read DirectInput, as TrackMania
//! does, ignore virtual-key events, and the reference stack sends scan codes too.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::{Action, ControlError, Controller};

/// Which keys drive.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    #[default]
    Arrows,
    Wasd,
}

/// The key that respawns the car.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RespawnKey {
    /// TrackMania's default.
    #[default]
    Delete,
    Backspace,
}

#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct KeyboardConfig {
    pub layout: Layout,
    pub respawn: RespawnKey,
    /// How long a tap (the respawn key) is held: at least one game frame, milliseconds.
    pub hold_ms: u64,
}

impl KeyboardConfig {
    /// The longest tap: a respawn tap held for seconds would be a stuck key of its own.
    pub const MAX_HOLD_MS: u64 = 5_000;

    pub fn validate(&self) -> Result<(), crate::ControlError> {
        if !(1..=Self::MAX_HOLD_MS).contains(&self.hold_ms) {
            return Err(crate::ControlError::Config(format!(
                "hold_ms = {} must lie in 1 … {} (a tap lasts at least one game frame)",
                self.hold_ms,
                Self::MAX_HOLD_MS
            )));
        }
        Ok(())
    }
}

impl Default for KeyboardConfig {
    fn default() -> Self {
        Self {
            layout: Layout::Arrows,
            respawn: RespawnKey::Delete,
            hold_ms: 50,
        }
    }
}

/// A key rtrl presses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Key {
    Up,
    Down,
    Left,
    Right,
    W,
    S,
    A,
    D,
    Delete,
    Backspace,
}

impl Key {
    /// Every key rtrl presses, in any layout.
    const ALL: [Key; 10] = [
        Key::Up,
        Key::Down,
        Key::Left,
        Key::Right,
        Key::W,
        Key::S,
        Key::A,
        Key::D,
        Key::Delete,
        Key::Backspace,
    ];

    /// The key's scan code (set 1, as Windows numbers them) and whether it is an extended key
    /// (an `E0` prefix: the arrows and Delete of the navigation block).
    #[cfg(windows)]
    fn scan_code(self) -> (u16, bool) {
        match self {
            Key::Up => (0x48, true),
            Key::Down => (0x50, true),
            Key::Left => (0x4B, true),
            Key::Right => (0x4D, true),
            Key::W => (0x11, false),
            Key::S => (0x1F, false),
            Key::A => (0x1E, false),
            Key::D => (0x20, false),
            Key::Delete => (0x53, true),
            Key::Backspace => (0x0E, false),
        }
    }
}

/// Sends key events: XTEST through enigo.
#[cfg(not(windows))]
struct KeySender(enigo::Enigo);

#[cfg(not(windows))]
impl KeySender {
    fn new() -> Result<Self, ControlError> {
        enigo::Enigo::new(&enigo::Settings::default())
            .map(Self)
            .map_err(|e| ControlError::Keyboard(e.to_string()))
    }

    fn send(&mut self, key: Key, press: bool) -> Result<(), ControlError> {
        use enigo::{Direction, Keyboard};
        let key = match key {
            Key::Up => enigo::Key::UpArrow,
            Key::Down => enigo::Key::DownArrow,
            Key::Left => enigo::Key::LeftArrow,
            Key::Right => enigo::Key::RightArrow,
            Key::W => enigo::Key::Unicode('w'),
            Key::S => enigo::Key::Unicode('s'),
            Key::A => enigo::Key::Unicode('a'),
            Key::D => enigo::Key::Unicode('d'),
            Key::Delete => enigo::Key::Delete,
            Key::Backspace => enigo::Key::Backspace,
        };
        let direction = if press {
            Direction::Press
        } else {
            Direction::Release
        };
        self.0
            .key(key, direction)
            .map_err(|e| ControlError::Keyboard(e.to_string()))
    }
}

/// Sends key events: scan codes through `SendInput`.
#[cfg(windows)]
struct KeySender;

#[cfg(windows)]
impl KeySender {
    fn new() -> Result<Self, ControlError> {
        Ok(Self)
    }

    fn send(&mut self, key: Key, press: bool) -> Result<(), ControlError> {
        use windows_sys::Win32::UI::Input::KeyboardAndMouse::{
            INPUT, INPUT_0, INPUT_KEYBOARD, KEYBDINPUT, KEYEVENTF_EXTENDEDKEY, KEYEVENTF_KEYUP,
            KEYEVENTF_SCANCODE, SendInput,
        };
        let (scan, extended) = key.scan_code();
        let mut flags = KEYEVENTF_SCANCODE;
        if extended {
            flags |= KEYEVENTF_EXTENDEDKEY;
        }
        if !press {
            flags |= KEYEVENTF_KEYUP;
        }
        let input = INPUT {
            r#type: INPUT_KEYBOARD,
            Anonymous: INPUT_0 {
                ki: KEYBDINPUT {
                    wVk: 0,
                    wScan: scan,
                    dwFlags: flags,
                    time: 0,
                    dwExtraInfo: 0,
                },
            },
        };
        // SAFETY: one initialised INPUT and its size.
        let sent = unsafe { SendInput(1, &input, std::mem::size_of::<INPUT>() as i32) };
        if sent == 1 {
            Ok(())
        } else {
            Err(ControlError::Keyboard(format!(
                "SendInput refused {key:?}: {} (a game running as administrator only takes \
                 keys from a program running as administrator too)",
                std::io::Error::last_os_error()
            )))
        }
    }
}

/// Sends a release of every key rtrl presses, in any layout, from a sender of its own: for a
/// process about to end without unwinding (on Windows, a closed console, a logoff or a
/// shutdown end the process as soon as the console handler returns), or a key another process
/// left held. Tries them all; the first error.
pub fn release_every_key_anywhere() -> Result<(), ControlError> {
    let mut sender = KeySender::new()?;
    let mut first = Ok(());
    for key in Key::ALL {
        let released = sender.send(key, false);
        if first.is_ok() {
            first = released;
        }
    }
    first
}

/// The four driving keys, in the order of [`Keys::held`].
#[derive(Clone, Copy, Debug)]
struct Keys([Key; 4]);

impl Keys {
    fn of(layout: Layout) -> Self {
        Self(match layout {
            Layout::Arrows => [Key::Up, Key::Down, Key::Left, Key::Right],
            Layout::Wasd => [Key::W, Key::S, Key::A, Key::D],
        })
    }

    /// Which of gas, brake, left, right an action holds.
    fn held(action: Action) -> [bool; 4] {
        let keys = action.through_keyboard();
        [
            keys.gas > 0.0,
            keys.brake > 0.0,
            keys.steer < 0.0,
            keys.steer > 0.0,
        ]
    }
}

/// Drives the focused window with key presses (XTEST on X11, scan codes on Windows).
pub struct KeyboardController {
    sender: KeySender,
    keys: Keys,
    respawn_key: Key,
    hold: Duration,
    held: [bool; 4],
}

impl KeyboardController {
    /// A controller that starts with every key it drives released: a process killed with keys
    /// held (SIGKILL, a crash) cannot let them go, and on X11 XTEST keys outlive their client,
    /// held and auto-repeating.
    pub fn new(config: &KeyboardConfig) -> Result<Self, ControlError> {
        let mut controller = Self {
            sender: KeySender::new()?,
            keys: Keys::of(config.layout),
            respawn_key: match config.respawn {
                RespawnKey::Delete => Key::Delete,
                RespawnKey::Backspace => Key::Backspace,
            },
            hold: Duration::from_millis(config.hold_ms),
            held: [false; 4],
        };
        controller.release_every_key()?;
        Ok(controller)
    }

    /// Sends a release of every key rtrl presses, held or not as far as we know; tries them all
    /// and returns the first error.
    fn release_every_key(&mut self) -> Result<(), ControlError> {
        self.held = [false; 4];
        let mut first = Ok(());
        for key in self.keys.0.into_iter().chain([self.respawn_key]) {
            let released = self.sender.send(key, false);
            if first.is_ok() {
                first = released;
            }
        }
        first
    }

    /// Which of gas, brake, left, right are held now.
    pub fn held(&self) -> [bool; 4] {
        self.held
    }
}

impl Controller for KeyboardController {
    fn apply(&mut self, action: Action) -> Result<(), ControlError> {
        let wanted = Keys::held(action);
        for (k, (key, want)) in self.keys.0.into_iter().zip(wanted).enumerate() {
            if want != self.held[k] {
                self.sender.send(key, want)?;
                self.held[k] = want;
            }
        }
        Ok(())
    }

    fn release_all(&mut self) -> Result<(), ControlError> {
        self.apply(Action::default())
    }

    fn respawn(&mut self) -> Result<(), ControlError> {
        self.release_all()?;
        self.sender.send(self.respawn_key, true)?;
        std::thread::sleep(self.hold);
        self.sender.send(self.respawn_key, false)
    }
}

impl Drop for KeyboardController {
    fn drop(&mut self) {
        // Every key, even after a failed release: a stuck key is the worst outcome.
        let _ = self.release_every_key();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_design_mapping_holds_the_right_keys() {
        assert_eq!(
            Keys::held(Action::new(0.3, 0.0, 0.0)),
            [true, false, false, false]
        );
        assert_eq!(
            Keys::held(Action::new(-1.0, 0.2, 0.4)),
            [false, true, false, false]
        );
        assert_eq!(
            Keys::held(Action::new(1.0, 1.0, -0.6)),
            [true, true, true, false]
        );
        assert_eq!(
            Keys::held(Action::new(0.0, 0.0, 0.51)),
            [false, false, false, true]
        );
    }
}
