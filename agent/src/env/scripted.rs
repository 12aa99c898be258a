//! A scripted world for the real-time loop: it does nothing but count and log when each action
//! was sent and each observation captured — the loop's own timing, for `rtrl bench --loop` and
//! the timing tests.

use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Instant;

use super::realtime::{Observed, RealTimeInterface};
use super::{ActionSpace, EnvError, Info, Observation, ObservationSpace};

/// What a [`ScriptedWorld`] saw, in order.
#[derive(Clone, Debug, Default)]
pub struct ScriptedLog {
    /// Each `send_control`: when, and the action.
    pub sent: Vec<(Instant, Vec<f32>)>,
    /// Each `observe`: when.
    pub captured: Vec<Instant>,
    /// How many times the world was paused.
    pub waits: usize,
}

/// Observation: how many observations it has taken this episode. Reward: 1 a step.
pub struct ScriptedWorld {
    default_action: Vec<f32>,
    log: Arc<Mutex<ScriptedLog>>,
    count: f32,
}

impl ScriptedWorld {
    /// A world taking actions of `default_action`'s length; the log is shared with the caller.
    pub fn new(default_action: Vec<f32>) -> (Self, Arc<Mutex<ScriptedLog>>) {
        let log = Arc::new(Mutex::new(ScriptedLog::default()));
        let world = Self {
            default_action,
            log: log.clone(),
            count: 0.0,
        };
        (world, log)
    }

    fn log(&self) -> MutexGuard<'_, ScriptedLog> {
        self.log.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn observation(&self) -> Observation {
        Observation {
            floats: vec![self.count],
            images: None,
        }
    }
}

impl RealTimeInterface for ScriptedWorld {
    fn observation_space(&self) -> ObservationSpace {
        ObservationSpace::floats(&[("count", 1)])
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace {
            dim: self.default_action.len(),
        }
    }

    fn default_action(&self) -> Vec<f32> {
        self.default_action.clone()
    }

    fn send_control(&mut self, action: &[f32]) -> Result<(), EnvError> {
        self.log().sent.push((Instant::now(), action.to_vec()));
        Ok(())
    }

    fn reset(&mut self, _seed: Option<u64>) -> Result<(Observation, Info), EnvError> {
        self.count = 0.0;
        Ok((self.observation(), Info::default()))
    }

    fn observe(&mut self) -> Result<Observed, EnvError> {
        self.log().captured.push(Instant::now());
        self.count += 1.0;
        Ok(Observed {
            observation: self.observation(),
            reward: 1.0,
            terminated: false,
            info: Info::default(),
        })
    }

    fn wait(&mut self) -> Result<(), EnvError> {
        self.log().waits += 1;
        Ok(())
    }
}
