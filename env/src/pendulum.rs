//! The classic pendulum swing-up (Gym's Pendulum-v1) with a continuous torque: a small, fast
//! sanity env for learning tests.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{ActionSpace, Env, EnvError, Info, Observation, ObservationSpace, Step, check_action};

const MAX_SPEED: f64 = 8.0;
const MAX_TORQUE: f64 = 2.0;
const DT: f64 = 0.05;
const GRAVITY: f64 = 10.0;
const MASS: f64 = 1.0;
const LENGTH: f64 = 1.0;

/// A pendulum hanging from a motor; the reward is highest upright and still.
#[derive(Clone, Debug)]
pub struct Pendulum {
    /// Angle from upright, radians.
    angle: f64,
    velocity: f64,
    steps: usize,
    max_steps: usize,
    rng: ChaCha8Rng,
}

impl Pendulum {
    /// Episodes of `max_steps` steps (Gym: 200).
    pub fn new(max_steps: usize, seed: u64) -> Self {
        Self {
            angle: std::f64::consts::PI,
            velocity: 0.0,
            steps: 0,
            max_steps,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    fn observation(&self) -> Observation {
        Observation {
            floats: vec![
                self.angle.cos() as f32,
                self.angle.sin() as f32,
                self.velocity as f32,
            ],
            images: None,
        }
    }
}

/// The angle folded into [-π, π).
fn normalize(angle: f64) -> f64 {
    use std::f64::consts::PI;
    (angle + PI).rem_euclid(2.0 * PI) - PI
}

impl Env for Pendulum {
    fn observation_space(&self) -> ObservationSpace {
        ObservationSpace::floats(&[("cos", 1), ("sin", 1), ("velocity", 1)])
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace { dim: 1 }
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<(Observation, Info), EnvError> {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        use std::f64::consts::PI;
        self.angle = self.rng.random_range(-PI..PI);
        self.velocity = self.rng.random_range(-1.0..1.0);
        self.steps = 0;
        Ok((self.observation(), Info::default()))
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        check_action(self.action_space(), action)?;
        let torque = f64::from(action[0]).clamp(-1.0, 1.0) * MAX_TORQUE;
        // cost = θ² + 0.1 θ̇² + 0.001 u² (Gym Pendulum-v1)
        let cost =
            normalize(self.angle).powi(2) + 0.1 * self.velocity.powi(2) + 0.001 * torque.powi(2);
        // θ̈ = 3g/(2l) sin θ + 3/(m l²) u, explicit Euler on θ̇ then θ
        let acceleration = 3.0 * GRAVITY / (2.0 * LENGTH) * self.angle.sin()
            + 3.0 / (MASS * LENGTH.powi(2)) * torque;
        self.velocity = (self.velocity + acceleration * DT).clamp(-MAX_SPEED, MAX_SPEED);
        self.angle += self.velocity * DT;
        self.steps += 1;
        Ok(Step {
            observation: self.observation(),
            reward: -cost,
            terminated: false,
            truncated: self.steps >= self.max_steps,
            info: Info::default(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode_return(env: &mut Pendulum, policy: impl Fn(&[f32]) -> f32) -> f64 {
        let (mut observation, _) = env.reset(Some(3)).unwrap();
        let mut total = 0.0;
        loop {
            let step = env.step(&[policy(&observation.floats)]).unwrap();
            total += step.reward;
            if step.done() {
                return total;
            }
            observation = step.observation;
        }
    }

    #[test]
    fn episodes_are_truncated_and_reproducible() {
        let mut env = Pendulum::new(200, 0);
        let first = episode_return(&mut env, |_| 0.0);
        assert_eq!(first, episode_return(&mut env, |_| 0.0));
        assert!(first < 0.0);
    }

    #[test]
    fn an_energy_pumping_controller_beats_doing_nothing() {
        // Energy E = θ̇²/2 + 15 cos θ grows at dE/dt = 3uθ̇: pump until upright (E = 15), then a
        // PD hold near the top.
        let controller = |obs: &[f32]| {
            let (cos, sin, velocity) = (obs[0], obs[1], obs[2]);
            if cos > 0.85 {
                (-10.0 * sin.atan2(cos) - 2.0 * velocity).clamp(-1.0, 1.0)
            } else {
                let energy = 0.5 * velocity * velocity + 15.0 * cos;
                if energy < 15.0 {
                    velocity.signum()
                } else {
                    -velocity.signum()
                }
            }
        };
        let mut env = Pendulum::new(200, 0);
        let good = episode_return(&mut env, controller);
        let idle = episode_return(&mut env, |_| 0.0);
        assert!(
            good > idle + 200.0,
            "controller {good:.0} vs idle {idle:.0}"
        );
    }
}
