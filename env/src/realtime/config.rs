//! `[real_time]`: the loop's time step, capture offset, timeout, action buffer, episode
//! length and capture mode.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::EnvError;

/// The loop's timing and episode settings (`[real_time]` in the config).
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct RealTimeConfig {
    /// Seconds per step (0.05: 20 Hz).
    pub time_step: f64,
    /// Seconds into a step at which the observation is captured.
    pub obs_capture: f64,
    /// A call later than this many time steps past a step's end restarts the clock.
    pub timeout_factor: f64,
    /// Actions kept in the observation, oldest first.
    pub act_buf_len: usize,
    /// Steps after which an episode is truncated: 2,000 (100 s at 20 Hz), as in the synthetic
    /// env, so that a learner's first laps (60–86 s on classic) can finish.
    pub ep_max_length: usize,
    /// Pause the world (release the controls) as soon as an episode ends.
    pub wait_on_done: bool,
    /// When observations are captured: `step` — once a step, at `obs_capture` into it (the
    /// reference semantics); `continuous` — high-rate mode: in a loop of their own, one every
    /// `time_step` (first at `obs_capture` after the reset), decoupled from the control steps;
    /// a step takes the newest and reports its measured delay ω in `info.delays`.
    pub capture: CaptureTiming,
}

/// When the real-time loop captures its observations.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum CaptureTiming {
    #[default]
    Step,
    Continuous,
}

impl Default for RealTimeConfig {
    fn default() -> Self {
        Self {
            time_step: 0.05,
            obs_capture: 0.04,
            timeout_factor: 1.0,
            act_buf_len: 2,
            ep_max_length: 2000,
            wait_on_done: true,
            capture: CaptureTiming::Step,
        }
    }
}

impl RealTimeConfig {
    /// This loop at `hz` steps a second, capturing at the same share of the step.
    pub fn at_rate(&self, hz: f64) -> Self {
        Self {
            time_step: 1.0 / hz,
            obs_capture: self.obs_capture / self.time_step / hz,
            ..self.clone()
        }
    }

    /// The longest time step, seconds (a step is a few ms to a second; a `Duration` holds no
    /// more than 1.8e19 s).
    pub const MAX_TIME_STEP: f64 = 60.0;

    pub fn validate(&self) -> Result<(), EnvError> {
        let positive = |x: f64| x > 0.0 && x.is_finite();
        let problem = if !(positive(self.time_step) && self.time_step <= Self::MAX_TIME_STEP) {
            Some(format!(
                "time_step = {:?} must lie in (0, {}] seconds",
                self.time_step,
                Self::MAX_TIME_STEP
            ))
        } else if !(0.0..=self.time_step).contains(&self.obs_capture) {
            Some(format!(
                "obs_capture = {} must lie between 0 and time_step = {}",
                self.obs_capture, self.time_step
            ))
        } else if !(positive(self.timeout_factor) && self.timeout_factor <= 100.0) {
            Some(format!(
                "timeout_factor = {:?} must lie in (0, 100]",
                self.timeout_factor
            ))
        } else if self.ep_max_length == 0 {
            Some("ep_max_length must be at least 1".to_owned())
        } else {
            None
        };
        match problem {
            Some(problem) => Err(EnvError::Setup(format!("[real_time] {problem}"))),
            None => Ok(()),
        }
    }

    pub(super) fn time_step(&self) -> Duration {
        Duration::from_secs_f64(self.time_step)
    }

    pub(super) fn obs_capture(&self) -> Duration {
        Duration::from_secs_f64(self.obs_capture)
    }

    pub(super) fn timeout(&self) -> Duration {
        Duration::from_secs_f64(self.timeout_factor * self.time_step)
    }
}
