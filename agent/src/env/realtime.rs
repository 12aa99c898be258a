//! The real-time loop (DESIGN.md §4, rtgym's semantics): elastic constant time steps, the
//! action sent at a step's start, the observation captured at a fixed offset on a worker thread
//! while the caller runs inference.

use std::collections::VecDeque;
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::observation::ActionBuffer;
use super::{ActionSpace, Env, EnvError, Info, Observation, ObservationSpace, Step, check_action};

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
    /// Steps after which an episode is truncated.
    pub ep_max_length: usize,
    /// Pause the world (release the controls) as soon as an episode ends.
    pub wait_on_done: bool,
}

impl Default for RealTimeConfig {
    fn default() -> Self {
        Self {
            time_step: 0.05,
            obs_capture: 0.04,
            timeout_factor: 1.0,
            act_buf_len: 2,
            ep_max_length: 1000,
            wait_on_done: true,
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

    pub fn validate(&self) -> Result<(), EnvError> {
        let positive = |x: f64| x > 0.0 && x.is_finite();
        let problem = if !positive(self.time_step) {
            Some(format!("time_step = {} must be positive", self.time_step))
        } else if !(0.0..=self.time_step).contains(&self.obs_capture) {
            Some(format!(
                "obs_capture = {} must lie between 0 and time_step = {}",
                self.obs_capture, self.time_step
            ))
        } else if !positive(self.timeout_factor) {
            Some(format!(
                "timeout_factor = {} must be positive",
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

    fn time_step(&self) -> Duration {
        Duration::from_secs_f64(self.time_step)
    }

    fn obs_capture(&self) -> Duration {
        Duration::from_secs_f64(self.obs_capture)
    }

    fn timeout(&self) -> Duration {
        Duration::from_secs_f64(self.timeout_factor * self.time_step)
    }
}

/// What a live world implements for [`RealTimeEnv`].
pub trait RealTimeInterface: Send + 'static {
    /// The observation's layout, without the action buffer.
    fn observation_space(&self) -> ObservationSpace;
    fn action_space(&self) -> ActionSpace;
    /// The action of a step nobody asked for (the first step of an episode, the pause).
    fn default_action(&self) -> Vec<f32>;
    /// Puts `action` into effect now; must not block.
    fn send_control(&mut self, action: &[f32]) -> Result<(), EnvError>;
    /// Starts an episode (may take seconds: respawn, countdown) and gives its first observation.
    fn reset(&mut self, seed: Option<u64>) -> Result<(Observation, Info), EnvError>;
    /// The observation now and the reward earned since the previous one.
    fn observe(&mut self) -> Result<Observed, EnvError>;
    /// Pauses the world between episodes; by default the default action.
    fn wait(&mut self) -> Result<(), EnvError> {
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

/// Sleeps until `deadline`: the system sleep until 2 ms before, then a spin, since a plain
/// sleep overshoots (on this project's VMs by up to 1 ms when idle, more under load).
pub fn sleep_until(deadline: Instant) {
    const SPIN: Duration = Duration::from_millis(2);
    loop {
        let now = Instant::now();
        let Some(left) = deadline
            .checked_duration_since(now)
            .filter(|d| !d.is_zero())
        else {
            return;
        };
        if left > SPIN {
            std::thread::sleep(left - SPIN);
        } else {
            std::hint::spin_loop();
        }
    }
}

/// Mean and standard deviation of a series of durations (Welford's online algorithm).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RunningStats {
    count: u64,
    mean: f64,
    m2: f64,
}

impl RunningStats {
    pub fn push(&mut self, value: f64) {
        self.count += 1;
        let delta = value - self.mean;
        self.mean += delta / self.count as f64;
        self.m2 += delta * (value - self.mean);
    }

    pub fn count(&self) -> u64 {
        self.count
    }

    pub fn mean(&self) -> f64 {
        self.mean
    }

    /// Population standard deviation.
    pub fn deviation(&self) -> f64 {
        if self.count == 0 {
            0.0
        } else {
            (self.m2 / self.count as f64).sqrt()
        }
    }
}

/// Step starts kept for the jitter percentiles.
const JITTER_WINDOW: usize = 10_000;

/// Every timing of the loop, in seconds (DESIGN.md §4).
#[derive(Clone, Debug, Default)]
pub struct Benchmarks {
    /// From one step's start (action sent) to the next.
    pub time_step: RunningStats,
    /// How long `step` blocked.
    pub join: RunningStats,
    /// From `step` returning to the next call (the caller's inference).
    pub inference: RunningStats,
    pub send_control: RunningStats,
    pub observe: RunningStats,
    /// From a step's nominal start to its observation's capture.
    pub capture_offset: RunningStats,
    /// Calls later than the timeout (the clock restarted).
    pub timeouts: u64,
    /// |actual − nominal| start of the last steps.
    start_jitter: VecDeque<f64>,
}

impl Benchmarks {
    /// The `q`-quantile (0…1) of the absolute start jitter of the last 10,000 steps, seconds.
    pub fn start_jitter(&self, q: f64) -> f64 {
        if self.start_jitter.is_empty() {
            return 0.0;
        }
        let mut sorted: Vec<f64> = self.start_jitter.iter().copied().collect();
        sorted.sort_by(f64::total_cmp);
        let at = ((sorted.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
        sorted[at]
    }

    fn push_jitter(&mut self, seconds: f64) {
        if self.start_jitter.len() == JITTER_WINDOW {
            self.start_jitter.pop_front();
        }
        self.start_jitter.push_back(seconds);
    }
}

/// What the worker does for a step: capture at `capture_at`.
struct CaptureCommand {
    capture_at: Instant,
}

struct CaptureReport {
    observed: Result<Observed, EnvError>,
    captured: Instant,
    observe: Duration,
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
/// the observation captured during it and starts the next step with `a`. The action is sent
/// from the caller's thread (no thread wake-up delays the step's start); the capture happens on
/// a worker thread, while the caller computes the next action.
pub struct RealTimeEnv<I: RealTimeInterface> {
    interface: Arc<Mutex<I>>,
    config: RealTimeConfig,
    observation_space: ObservationSpace,
    action_space: ActionSpace,
    default_action: Vec<f32>,
    actions: ActionBuffer,
    commands: Option<Sender<CaptureCommand>>,
    reports: Receiver<CaptureReport>,
    worker: Option<JoinHandle<()>>,
    /// The step in flight, if any.
    running: Option<Running>,
    /// A finished step's capture kept across a `wait` (the next `step` returns it).
    paused: Option<CaptureReport>,
    previous_start: Option<Instant>,
    returned_at: Option<Instant>,
    steps: usize,
    benchmarks: Benchmarks,
}

fn lock<I>(interface: &Mutex<I>) -> MutexGuard<'_, I> {
    interface.lock().unwrap_or_else(|e| e.into_inner())
}

impl<I: RealTimeInterface> RealTimeEnv<I> {
    pub fn new(interface: I, config: RealTimeConfig) -> Result<Self, EnvError> {
        config.validate()?;
        let observation_space = interface.observation_space();
        let action_space = interface.action_space();
        let default_action = interface.default_action();
        check_action(action_space, &default_action)?;
        let interface = Arc::new(Mutex::new(interface));
        let (commands, inbox) = mpsc::channel::<CaptureCommand>();
        let (outbox, reports) = mpsc::channel();
        let shared = interface.clone();
        let worker = std::thread::Builder::new()
            .name("rtrl-capture".into())
            .spawn(move || {
                for command in inbox {
                    sleep_until(command.capture_at);
                    let mut interface = lock(&shared);
                    let captured = Instant::now();
                    let observed = interface.observe();
                    let report = CaptureReport {
                        observed,
                        captured,
                        observe: captured.elapsed(),
                    };
                    if outbox.send(report).is_err() {
                        return;
                    }
                }
            })
            .map_err(|e| EnvError::Worker(format!("cannot start the worker thread: {e}")))?;
        Ok(Self {
            actions: ActionBuffer::new(config.act_buf_len, action_space.dim),
            interface,
            config,
            observation_space,
            action_space,
            default_action,
            commands: Some(commands),
            reports,
            worker: Some(worker),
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

    /// Pauses the world (the interface's `wait`) after the step in flight; the next `step`
    /// returns that step's observation and restarts the clock without a timeout warning.
    pub fn wait(&mut self) -> Result<(), EnvError> {
        if self.running.take().is_some() {
            self.paused = Some(self.receive()?);
        }
        lock(&self.interface).wait()
    }

    /// Starts a step: sends `action` now and has the worker capture at
    /// `nominal_start + obs_capture`.
    fn start_step(&mut self, action: &[f32], nominal_start: Instant) -> Result<(), EnvError> {
        let started = Instant::now();
        lock(&self.interface).send_control(action)?;
        let send_control = started.elapsed();
        let command = CaptureCommand {
            capture_at: nominal_start + self.config.obs_capture(),
        };
        self.commands
            .as_ref()
            .and_then(|commands| commands.send(command).ok())
            .ok_or_else(|| EnvError::Worker("it is gone".into()))?;
        self.running = Some(Running {
            nominal_start,
            nominal_end: nominal_start + self.config.time_step(),
            started,
            send_control,
        });
        Ok(())
    }

    fn receive(&mut self) -> Result<CaptureReport, EnvError> {
        self.reports
            .recv()
            .map_err(|_| EnvError::Worker("it panicked or stopped during a step".into()))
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
        tracing::warn!(
            "time step timed out: step called {:.1} ms after the step's end (timeout {:.1} ms); \
             the clock restarts",
            late.as_secs_f64() * 1e3,
            self.config.timeout().as_secs_f64() * 1e3
        );
        now
    }

    fn record(&mut self, report: &CaptureReport, running: Running) {
        let b = &mut self.benchmarks;
        if let Some(previous) = self.previous_start {
            b.time_step.push((running.started - previous).as_secs_f64());
        }
        self.previous_start = Some(running.started);
        b.send_control.push(running.send_control.as_secs_f64());
        b.observe.push(report.observe.as_secs_f64());
        b.capture_offset.push(
            report
                .captured
                .saturating_duration_since(running.nominal_start)
                .as_secs_f64(),
        );
        let jitter = if running.started >= running.nominal_start {
            running.started - running.nominal_start
        } else {
            running.nominal_start - running.started
        };
        b.push_jitter(jitter.as_secs_f64());
    }
}

impl<I: RealTimeInterface> Env for RealTimeEnv<I> {
    fn observation_space(&self) -> ObservationSpace {
        self.actions.extend_space(self.observation_space.clone())
    }

    fn action_space(&self) -> ActionSpace {
        self.action_space
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<(Observation, Info), EnvError> {
        if self.running.take().is_some() {
            self.receive()?;
        }
        self.paused = None;
        let (mut observation, info) = lock(&self.interface).reset(seed)?;
        self.actions.reset(&self.default_action);
        self.actions.append_to(&mut observation);
        self.steps = 0;
        self.previous_start = None;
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
        let (report, next_start) = match (self.running.take(), self.paused.take()) {
            (Some(running), _) => {
                let next_start = self.wait_for_step_end(running);
                let report = self.receive()?;
                self.record(&report, running);
                (report, next_start)
            }
            (None, Some(report)) => (report, Instant::now()),
            (None, None) => return Err(EnvError::EpisodeOver),
        };
        let observed = report.observed?;
        self.actions.push(action);
        self.steps += 1;
        let truncated = !observed.terminated && self.steps >= self.config.ep_max_length;
        if observed.terminated || truncated {
            if self.config.wait_on_done {
                lock(&self.interface).wait()?;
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
            info: observed.info,
        })
    }
}

impl<I: RealTimeInterface> Drop for RealTimeEnv<I> {
    fn drop(&mut self) {
        // Closing the channel ends the worker after the step in flight; the interface (and the
        // controller it holds, which lets go of every key) drops with the last Arc.
        self.commands = None;
        if let Some(worker) = self.worker.take() {
            let _ = worker.join();
        }
    }
}
