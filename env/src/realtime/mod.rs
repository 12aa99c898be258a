//! The real-time loop: elastic constant time steps, the action sent at a step's start, the
//! observation captured at a fixed offset on a worker thread while the caller runs inference —
//! or, in high-rate mode, captured in a loop of its own, each observation stamped with its
//! capture time and its delay ω measured.
//!
//! - `config.rs`, `[real_time]`;
//! - `timing.rs`, sleeps, statistics, [`Benchmarks`] and [`LoopReport`];
//! - `capture.rs`, the capture thread and the loop's state about it;
//! - here: the interface a live world implements and [`RealTimeEnv`], whose `step` reads
//!   like rtgym's: wait for the step's end, take its observation, start the next step.

mod capture;
mod config;
mod timing;

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::{Duration, Instant};

pub use config::{CaptureTiming, RealTimeConfig};
pub use timing::{Benchmarks, LoopReport, RunningStats, sleep_until};

use self::capture::{CaptureThread, Newest};
use self::timing::push_window;
use crate::observation::ActionBuffer;
use crate::{
    ActionSpace, Delays, Env, EnvError, Info, Observation, ObservationSpace, Step, check_action,
};

/// What a live world implements for [`RealTimeEnv`]. The methods take `&self` because two
/// threads call them at once: the caller's sends controls while the capture thread observes,
/// so an implementation locks its controls and its sight apart (a control must never wait for
/// a capture).
pub trait RealTimeInterface: Send + Sync + 'static {
    /// The observation's layout, without the action buffer.
    fn observation_space(&self) -> ObservationSpace;
    fn action_space(&self) -> ActionSpace;
    /// The action of a step nobody asked for (the first step of an episode, the pause).
    fn default_action(&self) -> Vec<f32>;
    /// Puts `action` into effect now; must not block.
    fn send_control(&self, action: &[f32]) -> Result<(), EnvError>;
    /// Starts an episode (may take seconds: respawn, countdown) and gives its first observation.
    fn reset(&self, seed: Option<u64>) -> Result<(Observation, Info), EnvError>;
    /// The observation now and the reward earned since the previous one.
    fn observe(&self) -> Result<Observed, EnvError>;
    /// Pauses the world between episodes; by default the default action.
    fn wait(&self) -> Result<(), EnvError> {
        let default = self.default_action();
        self.send_control(&default)
    }
}

/// What [`RealTimeInterface::observe`] returns.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Observed {
    pub observation: Observation,
    pub reward: f64,
    pub terminated: bool,
    pub info: Info,
}

/// A step that has started.
#[derive(Clone, Copy, Debug)]
struct Running {
    nominal_start: Instant,
    nominal_end: Instant,
    /// When its action was sent, and how long sending took.
    started: Instant,
    send_control: Duration,
}

/// The live loop as a turn-based [`Env`]: `step(a)` waits for the current step's end, takes
/// the observation captured during it (continuous capture: the newest one) and starts the next
/// step with `a`. The action is sent from the caller's thread (no thread wake-up delays the
/// step's start); the capture happens on a worker thread, while the caller computes the next
/// action.
pub struct RealTimeEnv<I: RealTimeInterface> {
    interface: Arc<I>,
    config: RealTimeConfig,
    observation_space: ObservationSpace,
    action_space: ActionSpace,
    default_action: Vec<f32>,
    actions: ActionBuffer,
    capture: CaptureThread,
    /// The step in flight, if any.
    running: Option<Running>,
    /// A finished step's observation kept across a `wait` (the next `step` returns it).
    paused: Option<Result<Newest, EnvError>>,
    previous_start: Option<Instant>,
    returned_at: Option<Instant>,
    /// When the newest actions were sent, oldest first (ω in high-rate mode).
    sent: VecDeque<Instant>,
    steps: usize,
    benchmarks: Benchmarks,
}

impl<I: RealTimeInterface> RealTimeEnv<I> {
    pub fn new(interface: I, config: RealTimeConfig) -> Result<Self, EnvError> {
        config.validate()?;
        let observation_space = interface.observation_space();
        let action_space = interface.action_space();
        let default_action = interface.default_action();
        check_action(action_space, &default_action)?;
        let interface = Arc::new(interface);
        let capture = CaptureThread::start(interface.clone())?;
        Ok(Self {
            actions: ActionBuffer::new(config.act_buf_len, action_space.dim),
            sent: VecDeque::with_capacity(config.act_buf_len + 1),
            interface,
            config,
            observation_space,
            action_space,
            default_action,
            capture,
            running: None,
            paused: None,
            previous_start: None,
            returned_at: None,
            steps: 0,
            benchmarks: Benchmarks::default(),
        })
    }

    pub fn config(&self) -> &RealTimeConfig {
        &self.config
    }

    /// Every timing so far.
    pub fn benchmarks(&self) -> &Benchmarks {
        &self.benchmarks
    }

    /// The world this loop drives (for its own figures; it is in use by the capture thread).
    pub fn interface(&self) -> &I {
        &self.interface
    }

    fn continuous(&self) -> bool {
        self.config.capture == CaptureTiming::Continuous
    }

    /// Starts a step: sends `action` now; in step mode has the worker capture at
    /// `nominal_start + obs_capture`, in continuous mode makes sure the stream runs.
    fn start_step(&mut self, action: &[f32], nominal_start: Instant) -> Result<(), EnvError> {
        let started = Instant::now();
        self.interface.send_control(action)?;
        let send_control = started.elapsed();
        // The buffer's actions and one more: enough to tell a delay past the buffer.
        if self.sent.len() > self.config.act_buf_len {
            self.sent.pop_front();
        }
        self.sent.push_back(started);
        let first_capture = nominal_start + self.config.obs_capture();
        let (end, period) = (
            nominal_start + self.config.time_step(),
            self.config.time_step(),
        );
        if self.continuous() {
            self.capture.keep_streaming(first_capture, end, period)?;
        } else {
            self.capture.capture_at(first_capture)?;
        }
        self.running = Some(Running {
            nominal_start,
            nominal_end: nominal_start + self.config.time_step(),
            started,
            send_control,
        });
        Ok(())
    }

    /// The observation of the step that just ended: in step mode the one captured during it;
    /// in continuous mode the newest arrived.
    fn newest(&mut self) -> Result<Newest, EnvError> {
        let continuous = self.continuous();
        let observe = &mut self.benchmarks.observe;
        if continuous {
            self.capture.newest(observe)
        } else {
            self.capture.captured(observe)
        }
    }

    /// In step mode an observation is captured during the step before its action is sent:
    /// ω = 0, α = 1 (the action takes effect when sent, one step after it was computed), κ = 0.
    const STEP_MODE_DELAYS: Delays = Delays {
        omega: 0,
        alpha: 1,
        kappa: 0,
    };

    /// ω: how many of the buffered actions were sent after the observation's capture — what
    /// the capture cannot show — as far as the action buffer covers (α = 1, κ = 0 as in step
    /// mode). Counted from the send times, not from the call's: a late call does not age the
    /// observation, and an action sent late is not taken for one sent on time.
    fn measured_delays(&mut self, captured: Instant) -> Delays {
        let omega = self.sent.iter().filter(|&&sent| sent > captured).count();
        let covered = self.config.act_buf_len.saturating_sub(1);
        if omega > covered {
            self.benchmarks.uncovered_delays += 1;
        }
        let reported = omega.min(covered);
        let counts = &mut self.benchmarks.omega_counts;
        if counts.len() <= reported {
            counts.resize(reported + 1, 0);
        }
        counts[reported] += 1;
        Delays {
            omega: reported,
            alpha: 1,
            kappa: 0,
        }
    }

    /// Waits for the end of the step in flight and says when the next one starts: at the
    /// nominal end (elastic: a late call shortens the next step), or now after a timeout.
    fn wait_for_step_end(&mut self, running: Running) -> Instant {
        let now = Instant::now();
        if now <= running.nominal_end {
            sleep_until(running.nominal_end);
            return running.nominal_end;
        }
        let late = now - running.nominal_end;
        if late <= self.config.timeout() {
            return running.nominal_end;
        }
        self.benchmarks.timeouts += 1;
        // Continuous capture aims at the restarted clock's step ends from the next step on.
        self.capture.reanchor();
        tracing::warn!(
            "time step timed out: step called {:.1} ms after the step's end (timeout {:.1} ms); \
             the clock restarts",
            late.as_secs_f64() * 1e3,
            self.config.timeout().as_secs_f64() * 1e3
        );
        now
    }

    fn record(&mut self, newest: Option<&Newest>, running: Running) {
        let continuous = self.continuous();
        let b = &mut self.benchmarks;
        b.steps += 1;
        if let Some(previous) = self.previous_start {
            b.time_step.push((running.started - previous).as_secs_f64());
        }
        self.previous_start = Some(running.started);
        b.send_control.push(running.send_control.as_secs_f64());
        if let Some(newest) = newest.filter(|_| !continuous) {
            let offset = newest
                .captured
                .saturating_duration_since(running.nominal_start);
            b.capture_offset.push(offset.as_secs_f64());
        }
        let jitter = if running.started >= running.nominal_start {
            running.started - running.nominal_start
        } else {
            running.nominal_start - running.started
        };
        push_window(&mut b.start_jitter, jitter.as_secs_f64());
    }
}

impl<I: RealTimeInterface> Env for RealTimeEnv<I> {
    /// Pauses the world (the interface's `wait`) after the step in flight; the next `step`
    /// returns that step's observation and restarts the clock without a timeout warning.
    fn pause(&mut self) -> Result<(), EnvError> {
        if self.running.take().is_some() {
            let newest = self.newest();
            self.capture.halt()?;
            self.paused = Some(newest);
        }
        self.interface.wait()
    }

    fn loop_report(&self) -> Option<LoopReport> {
        Some(self.benchmarks.report())
    }

    fn observation_space(&self) -> ObservationSpace {
        self.actions.extend_space(self.observation_space.clone())
    }

    fn action_space(&self) -> ActionSpace {
        self.action_space
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<(Observation, Info), EnvError> {
        if self.running.take().is_some() && !self.continuous() {
            self.capture.drop_capture()?;
        }
        self.capture.halt()?;
        self.paused = None;
        self.capture.forget();
        let (mut observation, info) = self.interface.reset(seed)?;
        let captured = Instant::now();
        self.actions.reset(&self.default_action);
        self.steps = 0;
        self.previous_start = None;
        self.sent.clear();
        if self.continuous() {
            self.capture.remember(Newest {
                observed: Observed {
                    observation: observation.clone(),
                    reward: 0.0,
                    terminated: false,
                    info: info.clone(),
                },
                captured,
            });
        }
        self.actions.append_to(&mut observation);
        let default = self.default_action.clone();
        self.start_step(&default, Instant::now())?;
        self.returned_at = Some(Instant::now());
        Ok((observation, info))
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        check_action(self.action_space, action)?;
        let called = Instant::now();
        if let Some(returned) = self.returned_at {
            self.benchmarks
                .inference
                .push((called - returned).as_secs_f64());
        }
        let (newest, next_start) = match (self.running.take(), self.paused.take()) {
            (Some(running), _) => {
                let next_start = self.wait_for_step_end(running);
                let newest = self.newest();
                self.record(newest.as_ref().ok(), running);
                (newest?, next_start)
            }
            (None, Some(newest)) => (newest?, Instant::now()),
            (None, None) => return Err(EnvError::EpisodeOver),
        };
        let Newest { observed, captured } = newest;
        push_window(
            &mut self.benchmarks.observation_age,
            captured.elapsed().as_secs_f64(),
        );
        let mut info = observed.info;
        info.delays = Some(if self.continuous() {
            self.measured_delays(captured)
        } else {
            Self::STEP_MODE_DELAYS
        });
        self.actions.push(action);
        self.steps += 1;
        let truncated = !observed.terminated && self.steps >= self.config.ep_max_length;
        if observed.terminated || truncated {
            self.capture.halt()?;
            if self.config.wait_on_done {
                self.interface.wait()?;
            }
        } else {
            self.start_step(action, next_start)?;
        }
        let mut observation = observed.observation;
        self.actions.append_to(&mut observation);
        let returned = Instant::now();
        self.benchmarks.join.push((returned - called).as_secs_f64());
        self.returned_at = Some(returned);
        Ok(Step {
            observation,
            reward: observed.reward,
            terminated: observed.terminated,
            truncated,
            info,
        })
    }
}
