//! The turn-based env a run learns in, built from its settings: the synthetic racing world or
//! the pendulum, with random delays or not.

use serde::{Deserialize, Serialize};

use crate::delayed::{DelayConfig, DelayedEnv};
use crate::pendulum::Pendulum;
use crate::sim::{RacingSettings, SimConfig, SimEnv};
use crate::{Env, EnvError};

/// Which turn-based env a run learns in (`[train] env`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum EnvKind {
    /// The synthetic racing world (`[sim]`).
    #[default]
    Sim,
    /// Gym's Pendulum-v1, 200-step episodes: the quick check of an algorithm.
    Pendulum,
}

impl std::str::FromStr for EnvKind {
    type Err = String;
    fn from_str(name: &str) -> Result<Self, String> {
        match name {
            "sim" => Ok(Self::Sim),
            "pendulum" => Ok(Self::Pendulum),
            _ => Err(format!("unknown env `{name}`: use sim or pendulum")),
        }
    }
}

/// Pendulum-v1's episode length.
pub const PENDULUM_STEPS: usize = 200;

/// The env of `kind`: SimEnv (lidar or images, `sim` and `racing`) or the pendulum, wrapped in
/// [`DelayedEnv`] when `delays` are given.
pub fn make_env(
    kind: EnvKind,
    sim: &SimConfig,
    racing: &RacingSettings,
    delays: Option<&DelayConfig>,
    seed: u64,
) -> Result<Box<dyn Env>, EnvError> {
    let env: Box<dyn Env> = match kind {
        EnvKind::Sim => Box::new(SimEnv::new(sim, racing, seed)?),
        EnvKind::Pendulum => Box::new(Pendulum::new(PENDULUM_STEPS, seed)),
    };
    Ok(match delays {
        Some(delays) => Box::new(DelayedEnv::new(env, delays.clone(), seed)?),
        None => env,
    })
}
