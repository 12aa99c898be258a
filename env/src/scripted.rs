//! A scripted world for the real-time loop: it does nothing but count and log when each action
//! was sent and each observation captured — the loop's own timing, for `rtrl bench --loop` and
//! the timing tests.

use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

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

/// Observation: how many observations it has taken this episode. Reward: 1 an observation.
pub struct ScriptedWorld {
    default_action: Vec<f32>,
    log: Arc<Mutex<ScriptedLog>>,
    count: Mutex<f32>,
    /// How long an observation takes (a slow capture).
    observe_time: Duration,
}

impl ScriptedWorld {
    /// A world taking actions of `default_action`'s length; the log is shared with the caller.
    pub fn new(default_action: Vec<f32>) -> (Self, Arc<Mutex<ScriptedLog>>) {
        let log = Arc::new(Mutex::new(ScriptedLog::default()));
        let world = Self {
            default_action,
            log: log.clone(),
            count: Mutex::new(0.0),
            observe_time: Duration::ZERO,
        };
        (world, log)
    }

    /// The same world with observations that take `observe_time` (spent before the capture
    /// is logged, as a capture that returns what it saw when it began would be).
    pub fn with_observe_time(self, observe_time: Duration) -> Self {
        Self {
            observe_time,
            ..self
        }
    }

    fn log(&self) -> MutexGuard<'_, ScriptedLog> {
        self.log.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn observation(count: f32) -> Observation {
        Observation {
            floats: vec![count],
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

    fn send_control(&self, action: &[f32]) -> Result<(), EnvError> {
        self.log().sent.push((Instant::now(), action.to_vec()));
        Ok(())
    }

    fn reset(&self, _seed: Option<u64>) -> Result<(Observation, Info), EnvError> {
        *self.count.lock().unwrap_or_else(|e| e.into_inner()) = 0.0;
        Ok((Self::observation(0.0), Info::default()))
    }

    fn observe(&self) -> Result<Observed, EnvError> {
        let began = Instant::now();
        std::thread::sleep(self.observe_time);
        self.log().captured.push(began);
        let mut count = self.count.lock().unwrap_or_else(|e| e.into_inner());
        *count += 1.0;
        Ok(Observed {
            observation: Self::observation(*count),
            reward: 1.0,
            terminated: false,
            info: Info::default(),
        })
    }

    fn wait(&self) -> Result<(), EnvError> {
        self.log().waits += 1;
        Ok(())
    }
}
