//! How the loop keeps and measures time: precise sleeps, running statistics, and every timing
//! of the loop with its summary for a person ([`LoopReport`]).

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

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
pub(super) fn sleep_plainly_until(deadline: Instant) {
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
    /// Steps of every episode.
    pub steps: u64,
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
    pub(super) start_jitter: VecDeque<f64>,
    /// Steps whose measured ω was beyond what the action buffer covers (continuous capture;
    /// reported as the largest ω it covers, `act_buf_len` − 1).
    pub uncovered_delays: u64,
    /// Continuous capture: how many steps reported each ω (index; capped, as reported).
    pub omega_counts: Vec<u64>,
    /// How old each step's observation was when the step returned it.
    pub(super) observation_age: VecDeque<f64>,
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
        let steps = self.steps;
        LoopReport {
            steps,
            mean_period_ms: ms(self.time_step.mean()),
            period_std_ms: ms(self.time_step.deviation()),
            jitter_p50_ms: ms(self.start_jitter(0.5)),
            jitter_p99_ms: ms(self.start_jitter(0.99)),
            observation_age_p50_ms: ms(self.observation_age(0.5)),
            observation_age_p99_ms: ms(self.observation_age(0.99)),
            timeouts: self.timeouts,
            timeouts_per_1000: self.timeouts as f64 * 1000.0 / steps.max(1) as f64,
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

pub(super) fn push_window(window: &mut VecDeque<f64>, seconds: f64) {
    if window.len() == JITTER_WINDOW {
        window.pop_front();
    }
    window.push_back(seconds);
}
