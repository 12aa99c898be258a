//! The keyboard as a controller: gas held while gas > 0, brake while brake > 0,
//! right while steer > 0.5, left while steer < −0.5; only key changes are sent; every key is
//! released when the controller is dropped, panics included.

use std::time::Duration;

use enigo::{Direction, Enigo, Key, Keyboard, Settings};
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

impl Default for KeyboardConfig {
    fn default() -> Self {
        Self {
            layout: Layout::Arrows,
            respawn: RespawnKey::Delete,
            hold_ms: 50,
        }
    }
}

/// The four driving keys, in the order of [`Keys::held`].
#[derive(Clone, Copy, Debug)]
struct Keys([Key; 4]);

impl Keys {
    fn of(layout: Layout) -> Self {
        Self(match layout {
            Layout::Arrows => [
                Key::UpArrow,
                Key::DownArrow,
                Key::LeftArrow,
                Key::RightArrow,
            ],
            Layout::Wasd => [
                Key::Unicode('w'),
                Key::Unicode('s'),
                Key::Unicode('a'),
                Key::Unicode('d'),
            ],
        })
    }

    /// Which of gas, brake, left, right an action holds.
    fn held(action: Action) -> [bool; 4] {
        [
            action.gas > 0.0,
            action.brake > 0.0,
            action.steer < -0.5,
            action.steer > 0.5,
        ]
    }
}

/// Drives the focused window with key presses (XTEST on X11, SendInput on Windows).
pub struct KeyboardController {
    enigo: Enigo,
    keys: Keys,
    respawn_key: Key,
    hold: Duration,
    held: [bool; 4],
}

impl KeyboardController {
    pub fn new(config: &KeyboardConfig) -> Result<Self, ControlError> {
        let enigo =
            Enigo::new(&Settings::default()).map_err(|e| ControlError::Keyboard(e.to_string()))?;
        Ok(Self {
            enigo,
            keys: Keys::of(config.layout),
            respawn_key: match config.respawn {
                RespawnKey::Delete => Key::Delete,
                RespawnKey::Backspace => Key::Backspace,
            },
            hold: Duration::from_millis(config.hold_ms),
            held: [false; 4],
        })
    }

    fn send(&mut self, key: Key, direction: Direction) -> Result<(), ControlError> {
        self.enigo
            .key(key, direction)
            .map_err(|e| ControlError::Keyboard(e.to_string()))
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
                let direction = if want {
                    Direction::Press
                } else {
                    Direction::Release
                };
                self.send(key, direction)?;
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
        self.send(self.respawn_key, Direction::Press)?;
        std::thread::sleep(self.hold);
        self.send(self.respawn_key, Direction::Release)
    }
}

impl Drop for KeyboardController {
    fn drop(&mut self) {
        // Every driving key, held or not as far as we know: a stuck key is the worst outcome.
        for key in self.keys.0 {
            let _ = self.enigo.key(key, Direction::Release);
        }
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
