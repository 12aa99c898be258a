//! Episodes driven by a fixed policy and how a run scores them: what `rtrl run`, the
//! evaluations of a training run and its final laps share.

use std::sync::atomic::{AtomicBool, Ordering};

use env::{Env, EnvError, LoopReport, Observation};
use serde::{Deserialize, Serialize};

/// How one episode went.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeReport {
    pub episode: u64,
    /// Training env steps taken so far (at the end of this episode).
    pub env_steps: u64,
    pub updates: u64,
    pub episode_return: f64,
    pub length: usize,
    /// Reached the finish (racing envs).
    pub finished: bool,
    pub lap_time: Option<f64>,
    /// Driven with the deterministic policy, not learned from.
    pub evaluation: bool,
    /// Seconds of training (all sessions of a resumed run) when the episode ended.
    pub wall_seconds: f64,
    /// The remote worker that drove it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub worker: Option<String>,
    /// A live game's loop when the episode ended.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub live_loop: Option<LoopFigures>,
}

/// How a live loop kept time over the run so far (the mean period and timeouts) and its last
/// 10,000 steps (the percentiles): what a dashboard follows of [`LoopReport`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LoopFigures {
    pub mean_period_ms: f64,
    pub jitter_p99_ms: f64,
    pub observation_age_p50_ms: f64,
    pub observation_age_p99_ms: f64,
    pub timeouts: u64,
}

impl From<&LoopReport> for LoopFigures {
    fn from(report: &LoopReport) -> Self {
        Self {
            mean_period_ms: report.mean_period_ms,
            jitter_p99_ms: report.jitter_p99_ms,
            observation_age_p50_ms: report.observation_age_p50_ms,
            observation_age_p99_ms: report.observation_age_p99_ms,
            timeouts: report.timeouts,
        }
    }
}

/// An episode driven by a fixed policy, with the positions it went through (racing envs).
#[derive(Clone, Debug, Default)]
pub struct Evaluation {
    pub report: EpisodeReport,
    pub positions: Vec<[f64; 3]>,
}

/// Runs one episode choosing actions with `act`.
pub fn evaluate<E: Env>(
    env: &mut E,
    act: impl FnMut(&Observation) -> Vec<f32>,
    seed: Option<u64>,
) -> Result<Evaluation, EnvError> {
    let never = AtomicBool::new(false);
    Ok(evaluate_until(env, act, seed, &never)?.expect("the episode is never stopped"))
}

/// Runs one episode choosing actions with `act`, unless `stop` is raised between two of its
/// steps: then it returns at once, with none (the caller drops the env, which lets go of the
/// controls).
pub fn evaluate_until<E: Env>(
    env: &mut E,
    mut act: impl FnMut(&Observation) -> Vec<f32>,
    seed: Option<u64>,
    stop: &AtomicBool,
) -> Result<Option<Evaluation>, EnvError> {
    let (mut observation, info) = env.reset(seed)?;
    let mut evaluation = Evaluation {
        report: EpisodeReport {
            evaluation: true,
            ..EpisodeReport::default()
        },
        positions: info.position.into_iter().collect(),
    };
    loop {
        if stop.load(Ordering::Relaxed) {
            return Ok(None);
        }
        let step = env.step(&act(&observation))?;
        let report = &mut evaluation.report;
        report.episode_return += step.reward;
        report.length += 1;
        report.lap_time = step.info.lap_time;
        report.finished = step.info.end == Some(reward::EpisodeEnd::Finished);
        evaluation.positions.extend(step.info.position);
        if step.done() {
            return Ok(Some(evaluation));
        }
        observation = step.observation;
    }
}

/// An evaluation summed up for a person or a dashboard: the mean return, the share of
/// finished laps and their mean time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EvaluationSummary {
    pub mean_return: f64,
    pub finished_fraction: f64,
    pub mean_finished_lap: Option<f64>,
}

impl EvaluationSummary {
    pub fn of(evaluations: &[Evaluation]) -> Self {
        let n = evaluations.len().max(1) as f64;
        let laps: Vec<f64> = evaluations
            .iter()
            .filter_map(|e| e.report.lap_time.filter(|_| e.report.finished))
            .collect();
        Self {
            mean_return: evaluations
                .iter()
                .map(|e| e.report.episode_return)
                .sum::<f64>()
                / n,
            finished_fraction: laps.len() as f64 / n,
            mean_finished_lap: (!laps.is_empty())
                .then(|| laps.iter().sum::<f64>() / laps.len() as f64),
        }
    }
}

/// How good an evaluation was: its mean return, then (racing) its mean lap time when every
/// lap finished.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Score {
    pub mean_return: f64,
    pub mean_lap_time: Option<f64>,
    pub env_steps: u64,
}

impl Score {
    pub fn of(evaluations: &[Evaluation], env_steps: u64) -> Self {
        let summary = EvaluationSummary::of(evaluations);
        Self {
            mean_return: summary.mean_return,
            mean_lap_time: summary
                .mean_finished_lap
                .filter(|_| summary.finished_fraction == 1.0),
            env_steps,
        }
    }

    /// A higher mean return (by more than 0.1 %), or the same with faster laps.
    pub fn beats(&self, other: &Score) -> bool {
        let margin = 1e-3 * other.mean_return.abs().max(1.0);
        if (self.mean_return - other.mean_return).abs() > margin {
            return self.mean_return > other.mean_return;
        }
        match (self.mean_lap_time, other.mean_lap_time) {
            (Some(ours), Some(theirs)) => ours < theirs,
            (Some(_), None) => true,
            _ => false,
        }
    }
}
