/// What the driver does in one time step: `[gas, brake, steer] ∈ [-1, 1]³`.
///
/// Gas and brake count only above zero (a trigger's `max(x, 0)`); steer is left (−1) to
/// right (+1).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Action {
    pub gas: f32,
    pub brake: f32,
    pub steer: f32,
}

impl Action {
    /// The action with every component clamped to [-1, 1] (NaN becomes 0).
    pub fn new(gas: f32, brake: f32, steer: f32) -> Self {
        let clamp = |x: f32| if x.is_nan() { 0.0 } else { x.clamp(-1.0, 1.0) };
        Self {
            gas: clamp(gas),
            brake: clamp(brake),
            steer: clamp(steer),
        }
    }

    /// From a policy's output vector `[gas, brake, steer]`.
    pub fn from_array([gas, brake, steer]: [f32; 3]) -> Self {
        Self::new(gas, brake, steer)
    }

    pub fn to_array(self) -> [f32; 3] {
        [self.gas, self.brake, self.steer]
    }

    /// The gas pedal as a trigger pulls it: `max(gas, 0)`.
    pub fn throttle(self) -> f32 {
        self.gas.max(0.0)
    }

    /// The brake pedal as a trigger pulls it: `max(brake, 0)`.
    pub fn braking(self) -> f32 {
        self.brake.max(0.0)
    }

    /// What the game gets of this action through the keyboard: gas and brake fully pressed
    /// while above 0, full lock right past 0.5 and left past −0.5, straight between — the keys
    /// the keyboard controller holds.
    pub fn through_keyboard(self) -> Self {
        let pressed = |x: f32| if x > 0.0 { 1.0 } else { 0.0 };
        let steer = if self.steer > 0.5 {
            1.0
        } else if self.steer < -0.5 {
            -1.0
        } else {
            0.0
        };
        Self {
            gas: pressed(self.gas),
            brake: pressed(self.brake),
            steer,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn components_are_clamped_and_nan_is_neutral() {
        let action = Action::new(2.0, f32::NAN, -7.0);
        assert_eq!(action.to_array(), [1.0, 0.0, -1.0]);
        assert_eq!(Action::from_array([-0.5, 0.25, 0.1]).throttle(), 0.0);
        assert_eq!(Action::from_array([-0.5, 0.25, 0.1]).braking(), 0.25);
    }

    #[test]
    fn through_the_keyboard_every_control_is_full_or_nothing() {
        let keys = |a: [f32; 3]| Action::from_array(a).through_keyboard().to_array();
        assert_eq!(keys([0.3, -0.2, 0.49]), [1.0, 0.0, 0.0]);
        assert_eq!(keys([0.0, 0.01, -0.51]), [0.0, 1.0, -1.0]);
        assert_eq!(keys([-1.0, 1.0, 0.6]), [0.0, 1.0, 1.0]);
    }
}
