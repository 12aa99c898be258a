//! The real-time loop: elastic constant time steps, the
//! action sent at a step's start, the observation captured at a fixed offset on a worker thread
//! while the caller runs inference — or, in high-rate mode, captured in a loop of its own, each
//! observation stamped with its capture time and its delay ω measured.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::mpsc::{self, Receiver, Sender, TryRecvError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::observation::ActionBuffer;
use super::{
    ActionSpace, Delays, Env, EnvError, Info, Observation, ObservationSpace, Step, check_action,
};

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
            ep_max_length: 1000,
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

/// Sleeps until about `deadline` without spinning (late by the system's wake-up latency).
fn sleep_plainly_until(deadline: Instant) {
    if let Some(left) = deadline.checked_duration_since(Instant::now()) {
        std::thread::sleep(left);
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

/// Every timing of the loop, in seconds.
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
    /// Steps whose measured ω was beyond what the action buffer covers (continuous capture;
    /// reported as the largest ω it covers, `act_buf_len` − 1).
    pub uncovered_delays: u64,
    /// Continuous capture: how many steps reported each ω (index; capped, as reported).
    pub omega_counts: Vec<u64>,
    /// How old each step's observation was when the step returned it.
    observation_age: VecDeque<f64>,
}

impl Benchmarks {
    /// The `q`-quantile (0…1) of the absolute start jitter of the last 10,000 steps, seconds.
    pub fn start_jitter(&self, q: f64) -> f64 {
        quantile(&self.start_jitter, q)
    }

    /// The `q`-quantile (0…1) of the age of the last 10,000 steps' observations (from their
    /// capture to the step returning them), seconds.
    pub fn observation_age(&self, q: f64) -> f64 {
        quantile(&self.observation_age, q)
    }

    /// The figures a person reads, in milliseconds.
    pub fn report(&self) -> LoopReport {
        let ms = |seconds: f64| seconds * 1e3;
        let steps = self.time_step.count() + 1;
        LoopReport {
            steps,
            mean_period_ms: ms(self.time_step.mean()),
            period_std_ms: ms(self.time_step.deviation()),
            jitter_p50_ms: ms(self.start_jitter(0.5)),
            jitter_p99_ms: ms(self.start_jitter(0.99)),
            observation_age_p50_ms: ms(self.observation_age(0.5)),
            observation_age_p99_ms: ms(self.observation_age(0.99)),
            timeouts: self.timeouts,
            timeouts_per_1000: self.timeouts as f64 * 1000.0 / steps as f64,
            uncovered_delays: self.uncovered_delays,
            omega_counts: self.omega_counts.clone(),
            observe_ms: ms(self.observe.mean()),
            send_control_ms: ms(self.send_control.mean()),
            inference_ms: ms(self.inference.mean()),
            join_ms: ms(self.join.mean()),
        }
    }
}

/// [`Benchmarks`] summed up (`rtrl run --live`, `rtrl bench --live`, live training).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LoopReport {
    pub steps: u64,
    pub mean_period_ms: f64,
    pub period_std_ms: f64,
    /// |actual − nominal| step start.
    pub jitter_p50_ms: f64,
    pub jitter_p99_ms: f64,
    /// From an observation's capture to the step returning it.
    pub observation_age_p50_ms: f64,
    pub observation_age_p99_ms: f64,
    pub timeouts: u64,
    pub timeouts_per_1000: f64,
    pub uncovered_delays: u64,
    /// Continuous capture: steps that reported ω = 0, 1, … `act_buf_len − 1` (empty in step
    /// mode).
    #[serde(default)]
    pub omega_counts: Vec<u64>,
    /// Mean durations: capturing and building an observation, sending a control, the caller's
    /// time between steps (inference), and `step` blocking.
    pub observe_ms: f64,
    pub send_control_ms: f64,
    pub inference_ms: f64,
    pub join_ms: f64,
}

impl LoopReport {
    /// One line for a person.
    pub fn line(&self) -> String {
        let omega = if self.omega_counts.is_empty() {
            String::new()
        } else {
            format!(", steps with ω = 0, 1, …: {:?}", self.omega_counts)
        };
        format!(
            "{} steps, period {:.3} ± {:.3} ms, start jitter p99 {:.3} ms, observation age p50 \
             {:.1} / p99 {:.1} ms, {} timeouts{omega}; observe {:.2} ms, inference {:.2} ms, \
             control {:.3} ms",
            self.steps,
            self.mean_period_ms,
            self.period_std_ms,
            self.jitter_p99_ms,
            self.observation_age_p50_ms,
            self.observation_age_p99_ms,
            self.timeouts,
            self.observe_ms,
            self.inference_ms,
            self.send_control_ms
        )
    }
}

fn quantile(window: &VecDeque<f64>, q: f64) -> f64 {
    if window.is_empty() {
        return 0.0;
    }
    let mut sorted: Vec<f64> = window.iter().copied().collect();
    sorted.sort_by(f64::total_cmp);
    let at = ((sorted.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
    sorted[at]
}

fn push_window(window: &mut VecDeque<f64>, seconds: f64) {
    if window.len() == JITTER_WINDOW {
        window.pop_front();
    }
    window.push_back(seconds);
}

/// What the capture thread is told.
enum CaptureCommand {
    /// Capture once at this instant (step mode).
    Once(Instant),
    /// Capture once every `period` (continuous mode), each timed to be done just before a
    /// step's end — the control clock's ends are `end`, `end + period`, … — until halted or
    /// until an observation ends the episode or fails. The first capture is at `first`.
    Stream {
        first: Instant,
        end: Instant,
        period: Duration,
    },
    /// Stop streaming; answered with [`CaptureReport::Halted`] once no capture is under way.
    Halt,
}

enum CaptureReport {
    Captured(Capture),
    Halted,
}

/// One observation, stamped.
struct Capture {
    observed: Result<Observed, EnvError>,
    captured: Instant,
    /// How long `observe` took.
    observe: Duration,
}

/// What a continuous capture leaves between its expected end and the step's end: it waits with
/// a plain sleep (which overshoots by up to a millisecond on a busy machine), never spinning
/// beside the control thread's spin at the step end.
const STREAM_MARGIN: Duration = Duration::from_micros(1500);

/// Continuous capture's schedule: captures timed to finish just before the control steps end.
struct Stream {
    /// The next capture.
    at: Instant,
    /// The next step end a capture is aimed at.
    end: Instant,
    period: Duration,
    /// How long an observation takes: running mean and mean absolute deviation, seconds.
    observe_mean: f64,
    observe_deviation: f64,
}

impl Stream {
    /// After a capture that took `took`, finished at `now`: the next, started early enough
    /// (mean + 3 deviations + [`STREAM_MARGIN`]) to be done before the next step end it can
    /// make, or at once when captures are slower than steps.
    fn schedule_next(&mut self, took: Duration, now: Instant) {
        const SMOOTHING: f64 = 0.1;
        let took = took.as_secs_f64();
        self.observe_deviation +=
            SMOOTHING * ((took - self.observe_mean).abs() - self.observe_deviation);
        self.observe_mean += SMOOTHING * (took - self.observe_mean);
        let lead = Duration::from_secs_f64(self.observe_mean + 3.0 * self.observe_deviation)
            + STREAM_MARGIN;
        if lead >= self.period {
            self.at = now;
            return;
        }
        while self.end <= now + lead {
            self.end += self.period;
        }
        self.at = self.end - lead;
    }
}

/// The capture thread: waits for commands, captures when told.
fn capture_loop<I: RealTimeInterface>(
    interface: &I,
    commands: Receiver<CaptureCommand>,
    reports: Sender<CaptureReport>,
) {
    let mut stream: Option<Stream> = None;
    loop {
        let command = if stream.is_some() {
            match commands.try_recv() {
                Ok(command) => Some(command),
                Err(TryRecvError::Empty) => None,
                Err(TryRecvError::Disconnected) => return,
            }
        } else {
            match commands.recv() {
                Ok(command) => Some(command),
                Err(_) => return,
            }
        };
        match command {
            Some(CaptureCommand::Once(at)) => {
                stream = None;
                sleep_until(at);
            }
            Some(CaptureCommand::Stream { first, end, period }) => {
                // The observe figures carry over a re-anchoring of the same stream.
                let (observe_mean, observe_deviation) = stream
                    .as_ref()
                    .map_or((0.0, 0.0), |s| (s.observe_mean, s.observe_deviation));
                stream = Some(Stream {
                    at: first,
                    end,
                    period,
                    observe_mean,
                    observe_deviation,
                });
                sleep_plainly_until(first);
            }
            Some(CaptureCommand::Halt) => {
                stream = None;
                if reports.send(CaptureReport::Halted).is_err() {
                    return;
                }
                continue;
            }
            None => sleep_plainly_until(stream.as_ref().expect("streaming").at),
        }
        let captured = Instant::now();
        let observed = interface.observe();
        let observe = captured.elapsed();
        let episode_over = observed.as_ref().map_or(true, |o| o.terminated);
        if let Some(schedule) = &mut stream {
            schedule.schedule_next(observe, Instant::now());
            if episode_over {
                stream = None;
            }
        }
        let report = Capture {
            observed,
            captured,
            observe,
        };
        if reports.send(CaptureReport::Captured(report)).is_err() {
            return;
        }
    }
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

/// The observation a step returns, with what it earned since the previous step's.
struct Newest {
    observed: Observed,
    captured: Instant,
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
    commands: Option<Sender<CaptureCommand>>,
    reports: Receiver<CaptureReport>,
    worker: Option<JoinHandle<()>>,
    /// Continuous capture: the stream is running.
    streaming: bool,
    /// Continuous capture: the control clock restarted (a timeout); the stream is to aim at
    /// its new step ends.
    reanchor: bool,
    /// The step in flight, if any.
    running: Option<Running>,
    /// A finished step's observation kept across a `wait` (the next `step` returns it).
    paused: Option<Result<Newest, EnvError>>,
    /// Continuous capture: the last observation returned, returned again (reward 0, older)
    /// when no newer one arrived during a step.
    last: Option<Newest>,
    previous_start: Option<Instant>,
    returned_at: Option<Instant>,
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
        let (commands, inbox) = mpsc::channel();
        let (outbox, reports) = mpsc::channel();
        let shared = interface.clone();
        let worker = std::thread::Builder::new()
            .name("rtrl-capture".into())
            .spawn(move || capture_loop(&*shared, inbox, outbox))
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
            streaming: false,
            reanchor: false,
            running: None,
            paused: None,
            last: None,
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

    /// Pauses the world (the interface's `wait`) after the step in flight; the next `step`
    /// returns that step's observation and restarts the clock without a timeout warning.
    pub fn wait(&mut self) -> Result<(), EnvError> {
        if self.running.take().is_some() {
            let newest = self.newest();
            self.halt()?;
            self.paused = Some(newest);
        }
        self.interface.wait()
    }

    fn command(&self, command: CaptureCommand) -> Result<(), EnvError> {
        self.commands
            .as_ref()
            .and_then(|commands| commands.send(command).ok())
            .ok_or_else(|| EnvError::Worker("it is gone".into()))
    }

    /// Starts a step: sends `action` now; in step mode has the worker capture at
    /// `nominal_start + obs_capture`, in continuous mode makes sure the stream runs.
    fn start_step(&mut self, action: &[f32], nominal_start: Instant) -> Result<(), EnvError> {
        let started = Instant::now();
        self.interface.send_control(action)?;
        let send_control = started.elapsed();
        let first_capture = nominal_start + self.config.obs_capture();
        if !self.continuous() {
            self.command(CaptureCommand::Once(first_capture))?;
        } else if !self.streaming || std::mem::take(&mut self.reanchor) {
            self.command(CaptureCommand::Stream {
                first: first_capture,
                end: nominal_start + self.config.time_step(),
                period: self.config.time_step(),
            })?;
            self.streaming = true;
        }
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

    fn take(&mut self, capture: Capture) -> Result<Newest, EnvError> {
        self.benchmarks.observe.push(capture.observe.as_secs_f64());
        Ok(Newest {
            observed: capture.observed?,
            captured: capture.captured,
        })
    }

    /// The observation of the step that just ended: in step mode the one captured during it;
    /// in continuous mode the newest arrived, with the rewards of those it supersedes (none is
    /// lost), or the last one again when none arrived.
    fn newest(&mut self) -> Result<Newest, EnvError> {
        if !self.continuous() {
            return match self.receive()? {
                CaptureReport::Captured(capture) => self.take(capture),
                CaptureReport::Halted => Err(EnvError::Worker("halted in step mode".into())),
            };
        }
        let mut newest: Option<Newest> = None;
        loop {
            let capture = match self.reports.try_recv() {
                Ok(CaptureReport::Captured(capture)) => capture,
                Ok(CaptureReport::Halted) => continue,
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => {
                    return Err(EnvError::Worker("it panicked or stopped".into()));
                }
            };
            let mut arrived = self.take(capture)?;
            if let Some(older) = newest {
                arrived.observed.reward += older.observed.reward;
            }
            let over = arrived.observed.terminated;
            newest = Some(arrived);
            if over {
                break;
            }
        }
        let newest = match (newest, self.last.take()) {
            (Some(newest), _) => newest,
            (None, Some(last)) => Newest {
                observed: Observed {
                    reward: 0.0,
                    ..last.observed
                },
                captured: last.captured,
            },
            (None, None) => return Err(EnvError::Worker("no observation arrived".into())),
        };
        self.last = Some(Newest {
            observed: newest.observed.clone(),
            captured: newest.captured,
        });
        Ok(newest)
    }

    /// Continuous mode: stops the stream and drops what it captured since (the world is
    /// paused or restarted).
    fn halt(&mut self) -> Result<(), EnvError> {
        if !std::mem::take(&mut self.streaming) {
            return Ok(());
        }
        self.command(CaptureCommand::Halt)?;
        while !matches!(self.receive()?, CaptureReport::Halted) {}
        Ok(())
    }

    /// ω: whole steps since the observation's capture, as far as the action buffer covers
    /// (α = 1, κ = 0: an action takes effect when sent, one step after it was computed).
    fn measured_delays(&mut self, age: Duration) -> Delays {
        let omega = (age.as_secs_f64() / self.config.time_step).floor() as usize;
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
        self.reanchor = true;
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
    fn observation_space(&self) -> ObservationSpace {
        self.actions.extend_space(self.observation_space.clone())
    }

    fn action_space(&self) -> ActionSpace {
        self.action_space
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<(Observation, Info), EnvError> {
        if self.running.take().is_some() && !self.continuous() {
            self.receive()?;
        }
        self.halt()?;
        self.paused = None;
        self.last = None;
        let (mut observation, info) = self.interface.reset(seed)?;
        let captured = Instant::now();
        self.actions.reset(&self.default_action);
        self.steps = 0;
        self.previous_start = None;
        if self.continuous() {
            self.last = Some(Newest {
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
        let age = captured.elapsed();
        push_window(&mut self.benchmarks.observation_age, age.as_secs_f64());
        let mut info = observed.info;
        if self.continuous() {
            info.delays = Some(self.measured_delays(age));
        }
        self.actions.push(action);
        self.steps += 1;
        let truncated = !observed.terminated && self.steps >= self.config.ep_max_length;
        if observed.terminated || truncated {
            self.halt()?;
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

impl<I: RealTimeInterface> Drop for RealTimeEnv<I> {
    fn drop(&mut self) {
        // Closing the channel ends the worker after the capture under way; the interface (and
        // the controller it holds, which lets go of every key) drops with the last Arc.
        self.commands = None;
        if let Some(worker) = self.worker.take() {
            let _ = worker.join();
        }
    }
}
