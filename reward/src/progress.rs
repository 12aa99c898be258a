//! The progress reward: how many demonstration-path points the car has newly
//! passed, and the rules that end an episode.

use serde::{Deserialize, Serialize};

use crate::path::{ReferencePath, distance};

/// Every constant of the reward. Defaults are the reference system's.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    /// Path points per unit of reward (100 points of 0.1 m: 1 per 10 m).
    pub points_per_unit: f64,
    /// The forward search stops after this many points without a new closest one.
    pub look_ahead: usize,
    /// A closest point further than this (metres) counts as no progress.
    pub max_distance: f64,
    /// Points searched backwards when there was no progress.
    pub look_back: usize,
    /// No-progress steps only count after this many steps of the episode.
    pub grace_steps: u64,
    /// More than this many no-progress steps in a row end the episode.
    pub max_no_progress_steps: u64,
    /// Added when the car reaches the finish.
    pub finish_bonus: f64,
    /// Taken from the reward of every step without progress, grace steps included; 0 is the
    /// reference's rule. Measured against runs stuck at the start, it does not unstick them
    /// (docs/experiments/stopping.md).
    pub no_progress_penalty: f64,
    /// Further than this from every searched point (metres), the car has strayed: the episode
    /// ends.
    pub stray_distance: f64,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            points_per_unit: 100.0,
            look_ahead: 500,
            max_distance: 100.0,
            look_back: 10,
            grace_steps: 70,
            max_no_progress_steps: 10,
            finish_bonus: 100.0,
            no_progress_penalty: 0.0,
            stray_distance: 150.0,
        }
    }
}

/// Why an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeEnd {
    Finished,
    NoProgress,
    Strayed,
}

/// One step's reward and why, for logs.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct RewardBreakdown {
    /// Newly passed path points / points per unit.
    pub progress: f64,
    /// The finish bonus, on the step that finishes.
    pub finish: f64,
    /// The no-progress penalty, on a step without progress.
    pub penalty: f64,
    /// progress + finish − penalty.
    pub total: f64,
    /// Index of the path point the car is at now.
    pub index: usize,
    /// Distance from the car to that point, metres.
    pub distance: f64,
    /// No-progress steps in a row.
    pub no_progress_steps: u64,
    pub end: Option<EpisodeEnd>,
}

/// Follows one episode along a reference path.
#[derive(Clone, Debug)]
pub struct ProgressReward {
    config: RewardConfig,
    points: Vec<[f64; 3]>,
    index: usize,
    steps: u64,
    no_progress_steps: u64,
}

impl ProgressReward {
    pub fn new(path: &ReferencePath, config: RewardConfig) -> Self {
        Self {
            config,
            points: path.points.clone(),
            index: 0,
            steps: 0,
            no_progress_steps: 0,
        }
    }

    /// A new episode from the start of the path.
    pub fn reset(&mut self) {
        self.index = 0;
        self.steps = 0;
        self.no_progress_steps = 0;
    }

    pub fn index(&self) -> usize {
        self.index
    }

    /// The reward of the step that brought the car to `position`; `finished` is the game's
    /// finish flag.
    pub fn step(&mut self, position: [f64; 3], finished: bool) -> RewardBreakdown {
        self.steps += 1;
        let config = &self.config;
        // Forward: the closest point, searching on while new minima keep coming (a point
        // further than max_distance is no progress).
        let (mut best, mut best_distance) = (self.index, f64::INFINITY);
        let mut since_minimum = 0;
        for index in self.index..self.points.len() {
            let d = distance(position, self.points[index]);
            if d <= best_distance {
                (best, best_distance) = (index, d);
                since_minimum = 0;
            } else {
                since_minimum += 1;
                if since_minimum >= config.look_ahead {
                    break;
                }
            }
        }
        if best_distance > config.max_distance {
            best = self.index;
        }
        let progress = (best - self.index) as f64 / config.points_per_unit;
        let mut end = None;
        let mut penalty = 0.0;
        if best == self.index {
            penalty = config.no_progress_penalty;
            // No progress: look back a little, so the index follows a car that reverses.
            let low = self.index.saturating_sub(config.look_back);
            let (mut back, mut back_distance) = (self.index, f64::INFINITY);
            for index in (low..=self.index).rev() {
                let d = distance(position, self.points[index]);
                if d <= back_distance {
                    (back, back_distance) = (index, d);
                }
            }
            best = back;
            best_distance = best_distance.min(back_distance);
            if self.steps > config.grace_steps {
                self.no_progress_steps += 1;
                if self.no_progress_steps > config.max_no_progress_steps {
                    end = Some(EpisodeEnd::NoProgress);
                }
            }
        } else {
            self.no_progress_steps = 0;
        }
        if best_distance > config.stray_distance {
            end = Some(EpisodeEnd::Strayed);
        }
        self.index = best;
        let finish = if finished { config.finish_bonus } else { 0.0 };
        if finished {
            end = Some(EpisodeEnd::Finished);
        }
        RewardBreakdown {
            progress,
            finish,
            penalty,
            total: progress + finish - penalty,
            index: self.index,
            distance: best_distance,
            no_progress_steps: self.no_progress_steps,
            end,
        }
    }
}
