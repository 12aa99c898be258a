//! A virtual Xbox 360 gamepad through the ViGEmBus driver (Windows only): right trigger =
//! max(gas, 0), left trigger = max(brake, 0), left stick x = steer; B respawns. Centred and
//! unplugged when dropped.

use std::time::Duration;

use vigem_client::{Client, TargetId, XButtons, XGamepad, Xbox360Wired};

use crate::{Action, ControlError, Controller};

const VIGEM_HELP: &str =
    "install the ViGEmBus driver (github.com/nefarius/ViGEmBus/releases), then reboot";

pub struct GamepadController {
    pad: Xbox360Wired<Client>,
    hold: Duration,
}

fn gamepad_error(e: vigem_client::Error) -> ControlError {
    match e {
        vigem_client::Error::BusNotFound => ControlError::Gamepad(format!(
            "the ViGEmBus driver is not installed: {VIGEM_HELP}"
        )),
        other => ControlError::Gamepad(format!("{other} ({VIGEM_HELP} if it is missing)")),
    }
}

impl GamepadController {
    pub fn new(hold_ms: u64) -> Result<Self, ControlError> {
        let client = Client::connect().map_err(gamepad_error)?;
        let mut pad = Xbox360Wired::new(client, TargetId::XBOX360_WIRED);
        pad.plugin().map_err(gamepad_error)?;
        pad.wait_ready().map_err(gamepad_error)?;
        Ok(Self {
            pad,
            hold: Duration::from_millis(hold_ms),
        })
    }

    fn send(&mut self, state: &XGamepad) -> Result<(), ControlError> {
        self.pad.update(state).map_err(gamepad_error)
    }
}

/// The gamepad state of an action.
fn state(action: Action) -> XGamepad {
    let trigger = |v: f32| (v.max(0.0) * 255.0).round() as u8;
    XGamepad {
        right_trigger: trigger(action.gas),
        left_trigger: trigger(action.brake),
        thumb_lx: (action.steer * 32767.0).round() as i16,
        ..XGamepad::default()
    }
}

impl Controller for GamepadController {
    fn apply(&mut self, action: Action) -> Result<(), ControlError> {
        self.send(&state(action))
    }

    fn release_all(&mut self) -> Result<(), ControlError> {
        self.send(&XGamepad::default())
    }

    fn respawn(&mut self) -> Result<(), ControlError> {
        let pressed = XGamepad {
            buttons: XButtons { raw: XButtons::B },
            ..XGamepad::default()
        };
        self.send(&pressed)?;
        std::thread::sleep(self.hold);
        self.release_all()
    }
}

impl Drop for GamepadController {
    fn drop(&mut self) {
        let _ = self.release_all();
        let _ = self.pad.unplug();
    }
}
