//! `[learner]` and `[train]` of the config: which algorithm learns with which networks, and
//! the schedule of a run. Plain data, read without libtorch (a policy file stores them).

use std::ops::RangeInclusive;
use std::path::PathBuf;

use env::EnvKind;
use policy::{CnnShape, InputShape};
use serde::{Deserialize, Serialize};

/// A `[learner]` or `[train]` setting that cannot be right, or networks that do not fit the
/// observations.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct ConfigError(pub String);

/// Which algorithm learns.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Algorithm {
    /// Soft Actor-Critic: twin Q(x, a) critics on single transitions.
    #[default]
    Sac,
    /// Real-Time Actor-Critic: state-value critics, the action being applied resampled (n = 1).
    Rtac,
    /// Delay-Correcting Actor-Critic: windows of K steps, the longest valid sub-trajectory.
    Dcac,
}

/// Where the critic updates of `tau_anneal_updates` are counted from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum AnnealOrigin {
    /// The run's first update.
    #[default]
    Start,
    /// The update at which the run first finished a lap, in training or in an evaluation
    /// (τ stays `tau` until then): the targets slow down once finish bonuses are in play,
    /// whenever that is. Measured: it kept fewer of classic's later laps than `Start`
    /// (docs/experiments/stability.md).
    FirstLap,
}

impl Algorithm {
    /// SAC, RTAC or DCAC.
    pub fn name(self) -> &'static str {
        match self {
            Self::Sac => "SAC",
            Self::Rtac => "RTAC",
            Self::Dcac => "DCAC",
        }
    }
}

impl std::str::FromStr for Algorithm {
    type Err = String;
    fn from_str(name: &str) -> Result<Self, String> {
        match name {
            "sac" => Ok(Self::Sac),
            "rtac" => Ok(Self::Rtac),
            "dcac" => Ok(Self::Dcac),
            _ => Err(format!("unknown algorithm `{name}`: use sac, rtac or dcac")),
        }
    }
}

/// `start` until the count `at` reaches `first`, then moving linearly to `end` by `last`, and
/// `end` from there on (`first = last`: a switch at `last`).
fn linear_schedule(start: f64, end: f64, [first, last]: [u64; 2], at: u64) -> f64 {
    let progress = if at >= last {
        1.0
    } else if at <= first {
        0.0
    } else {
        (at - first) as f64 / (last - first) as f64
    };
    start + (end - start) * progress
}

/// `[learner]` in the config; defaults are the DCAC paper's except these, each measured on
/// `classic` (docs/experiments/stability.md). The entropy coefficient is fixed at 0.01: the
/// paper's α = 1 suits its MuJoCo rewards, while a racing step earns about 0.15 (0.75 scaled),
/// and a learned α let the entropy fall to −8 and then pushed α up until each step's soft
/// reward α·H + s·r turned negative, where ending the episode is the best move. The critics
/// learn at 1e-4 (at 3e-4 their error grew with every finish bonus and the policy collapsed
/// within 14k steps) and the actor five times slower (two time scales: it follows the critics'
/// average instead of each update's error). γ = 0.98 and τ = 0.002 slow the critics'
/// overestimation through bootstrapping, which made a lapping car stop: with the paper's
/// 0.99 and 0.005 one seed in three stopped; with these, four seeds of five kept every later
/// evaluation lap over 60,000 steps, and with τ moving on to 0.001 between critic updates
/// 5,000 and 15,000 (once the first laps are learnt) seven of seven. The oval's slowest run
/// needs more updates in its first 15,000 steps: two a step until then (`[train]
/// updates_per_step`, `updates_per_step_final`), so τ leaves 0.002 at update 10,000 and
/// reaches 0.001 at update 23,333 (env step 18,333); after that, one update a step at
/// τ = 0.001 as before. Two updates a step throughout lost a classic seed late in its run
/// under each of the four target schedules measured with them.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    pub algorithm: Algorithm,
    /// Adam's step size for the critics (the actor's is a fifth of it unless `actor_learning_rate`).
    pub learning_rate: f64,
    /// The actor's step size where it is set; by default `learning_rate / 5` (two time
    /// scales: an actor slower than its critics follows their average instead of each
    /// update's error). [`LearnerConfig::actor_step_size`] is the one in use.
    pub actor_learning_rate: Option<f64>,
    /// Discount γ.
    pub gamma: f64,
    /// Polyak rate τ of the target critics (from the first update).
    pub tau: f64,
    /// Where set, τ moves linearly from `tau` to this over the critic updates
    /// `tau_anneal_updates`, and stays there: targets that follow fast while a run learns its
    /// first laps and slowly once it keeps them. `tau_final = tau` keeps τ constant.
    pub tau_final: Option<f64>,
    /// The first and last critic update of `tau_final`'s move, counted from `tau_anneal_from`.
    pub tau_anneal_updates: [u64; 2],
    /// `"start"`: the anneal's updates count from the run's first update; `"first-lap"`: from
    /// its first finished lap (none yet: τ is `tau`).
    pub tau_anneal_from: AnnealOrigin,
    /// Rewards are multiplied by this before learning.
    pub reward_scale: f64,
    /// Entropy coefficient α; with `learn_alpha` its starting value.
    pub alpha: f64,
    /// Tune α to keep the policy's entropy near `target_entropy`.
    pub learn_alpha: bool,
    /// Entropy the learned α aims for (default: −action dimension).
    pub target_entropy: Option<f64>,
    /// Hidden layer widths of every network.
    pub hidden: Vec<i64>,
    /// The CNN each network puts before its hidden layers for the image pipeline.
    pub cnn: CnnShape,
    pub batch_size: usize,
    /// Layer normalisation (Ba et al. 2016) after each hidden layer of the critics, before
    /// its ReLU: bounded features keep a critic's values from running away where a finish
    /// bonus lifts its targets.
    pub critic_layer_norm: bool,
    /// Each gradient step's gradients are scaled down to this global L2 norm when above it.
    pub max_grad_norm: Option<f64>,
    /// The critics' loss is Huber's with this δ (in scaled reward units): the squared error
    /// within δ, and beyond it a constant pull, so a finish bonus the lidar cannot see coming
    /// does not dominate the critics' gradient. The default 10 lies above the everyday TD
    /// errors (a step's scaled reward is about 1) and far below a finish bonus (500); `inf`
    /// is the squared error everywhere.
    pub huber_delta: f64,
    /// N, the critics learned side by side (2: SAC's and DCAC's twins; 10: REDQ's ensemble).
    pub critics: usize,
    /// M ≤ N, the critics each target takes its minimum over: all N, or — REDQ (Chen et al.
    /// 2021) — a random M of them drawn anew each update, while the actor then climbs the
    /// ensemble's mean instead of its minimum.
    pub target_critics: usize,
    /// SAC's update written out for MLPs on the CPU (`learn/src/mlp_sac.rs`: the same
    /// equations without libtorch's per-operation cost) wherever it applies: no CNN, no
    /// layer normalisation. `false` runs every update through libtorch's autograd.
    pub handwritten_update: bool,
}

/// How many times slower than its critics the actor learns unless `actor_learning_rate` says.
pub const ACTOR_SLOWDOWN: f64 = 5.0;

impl LearnerConfig {
    /// The actor's Adam step size: `actor_learning_rate`, else `learning_rate / ACTOR_SLOWDOWN`.
    pub fn actor_step_size(&self) -> f64 {
        self.actor_learning_rate
            .unwrap_or(self.learning_rate / ACTOR_SLOWDOWN)
    }

    /// τ after `updates` critic updates, `first_lap` of them made by the run's first finished
    /// lap: `tau`, moving linearly to `tau_final` (where set) between the updates
    /// `tau_anneal_updates` counted from `tau_anneal_from`.
    pub fn target_rate(&self, updates: u64, first_lap: Option<u64>) -> f64 {
        let Some(tau_final) = self.tau_final else {
            return self.tau;
        };
        let updates = match (self.tau_anneal_from, first_lap) {
            (AnnealOrigin::Start, _) => updates,
            (AnnealOrigin::FirstLap, Some(first_lap)) => updates.saturating_sub(first_lap),
            (AnnealOrigin::FirstLap, None) => return self.tau,
        };
        linear_schedule(self.tau, tau_final, self.tau_anneal_updates, updates)
    }

    /// The algorithm, and the critics where they are not its twins: "SAC", "SAC with 10
    /// critics (a random 2 in each target: REDQ)".
    pub fn describe(&self) -> String {
        let name = self.algorithm.name();
        match (self.critics, self.target_critics) {
            (2, 2) => name.to_owned(),
            (n, m) if m < n => {
                format!("{name} with {n} critics (a random {m} in each target: REDQ)")
            }
            (n, _) => format!("{name} with {n} critics"),
        }
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.batch_size == 0 || self.hidden.iter().any(|&width| width <= 0) {
            return Err(ConfigError(
                "[learner] batch_size and every hidden width must be positive".into(),
            ));
        }
        if !(0.0..=1.0).contains(&self.gamma) || !(0.0..=1.0).contains(&self.tau) {
            return Err(ConfigError(format!(
                "[learner] gamma = {} and tau = {} must lie in [0, 1]",
                self.gamma, self.tau
            )));
        }
        let [first, last] = self.tau_anneal_updates;
        if self
            .tau_final
            .is_some_and(|rate| !(0.0..=1.0).contains(&rate))
            || first > last
        {
            return Err(ConfigError(format!(
                "[learner] tau_final must lie in [0, 1] and tau_anneal_updates = [{first}, \
                 {last}] must not end before it starts"
            )));
        }
        let not_positive = |value: Option<f64>| value.is_some_and(|v| v.is_nan() || v <= 0.0);
        if not_positive(self.max_grad_norm)
            || not_positive(Some(self.huber_delta))
            || not_positive(self.actor_learning_rate)
        {
            return Err(ConfigError(
                "[learner] max_grad_norm, huber_delta and actor_learning_rate must be positive"
                    .into(),
            ));
        }
        if !(1..=self.critics).contains(&self.target_critics) {
            return Err(ConfigError(format!(
                "[learner] target_critics = {} must lie in 1 … critics = {}",
                self.target_critics, self.critics
            )));
        }
        if self.alpha <= 0.0 || self.learning_rate <= 0.0 {
            return Err(ConfigError(
                "[learner] alpha and learning_rate must be positive".into(),
            ));
        }
        self.cnn.validate().map_err(|e| ConfigError(e.0))
    }

    /// The networks this config builds for observations of `input`.
    pub fn architecture(&self, input: InputShape) -> Architecture {
        Architecture {
            input,
            hidden: self.hidden.clone(),
            cnn: self.cnn.clone(),
            critic_layer_norm: self.critic_layer_norm,
        }
    }
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            algorithm: Algorithm::Sac,
            learning_rate: 1e-4,
            actor_learning_rate: None,
            gamma: 0.98,
            tau: 0.002,
            tau_final: Some(0.001),
            tau_anneal_updates: [10_000, 23_333],
            tau_anneal_from: AnnealOrigin::Start,
            reward_scale: 5.0,
            alpha: 0.01,
            learn_alpha: false,
            target_entropy: None,
            hidden: vec![256, 256],
            cnn: CnnShape::default(),
            batch_size: 256,
            critic_layer_norm: false,
            max_grad_norm: None,
            huber_delta: 10.0,
            critics: 2,
            target_critics: 2,
            handwritten_update: true,
        }
    }
}

/// `[train]` in the config.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub env: EnvKind,
    /// Wrap the env in DelayedEnv with the `[delays]` laws (for RTAC and DCAC).
    pub delayed: bool,
    /// The budget: training ends with the episode during which this many env steps are reached.
    pub steps: usize,
    /// Steps of uniformly random actions before the first update (the paper's 10,000 is
    /// twice what the synthetic track needs).
    pub start_steps: usize,
    /// Gradient updates per environment step once training has started. Two by default until
    /// env step 15,000 (`updates_anneal_steps`), then one (`updates_per_step_final`): the oval's
    /// slowest runs lap within 15,000 steps only with two, and two throughout lost a classic
    /// seed late in its run (docs/experiments/stability.md).
    pub updates_per_step: f64,
    /// Where set, the updates per step move linearly from `updates_per_step` to this over the
    /// env steps `updates_anneal_steps`, and stay there: many updates while the first laps are
    /// learnt, fewer once the run keeps them.
    pub updates_per_step_final: Option<f64>,
    /// The first and last env step of `updates_per_step_final`'s move (equal: a switch).
    pub updates_anneal_steps: [u64; 2],
    /// Correlation ρ from one step to the next of the exploring policy's noise ε in
    /// a = tanh(μ + σε), in [0, 1): ε_t = ρ ε_{t−1} + √(1 − ρ²) z_t (each ε_t still standard
    /// normal). 0 draws ε anew every step, as SAC does; 0.97 (a time constant of about 33
    /// steps) gets a car going that white noise leaves stuck (docs/experiments/stopping.md).
    pub exploration_correlation: f64,
    /// Transitions the replay memory keeps.
    pub memory_size: usize,
    /// Env steps between evaluations (taken at the next episode end).
    pub eval_every: usize,
    /// Deterministic episodes per evaluation; the best evaluation's actor is the run's policy.
    pub eval_episodes: usize,
    /// Deterministic episodes of the final evaluation of the saved policy.
    pub final_eval_episodes: usize,
    /// Largest sideways offset (metres) and heading error (degrees) of the seeded starts of
    /// evaluation laps on the synthetic track (and of `rtrl run`), so that they differ.
    pub eval_start_lateral: f64,
    pub eval_start_heading: f64,
    /// Env steps between checkpoints (taken at the next episode end; also at the end).
    pub checkpoint_every: usize,
    /// Updates averaged into one line of `updates.jsonl`.
    pub report_every: usize,
    /// Recorded drives (sequence folders with telemetry, from `rtrl record --sim --frames` or
    /// `rtrl capture --telemetry`) replayed into the replay memory before a run starts.
    pub demonstrations: Vec<PathBuf>,
}

impl TrainConfig {
    /// The updates owed by the env steps `steps` (numbered from 1): `updates_per_step` each,
    /// moving to `updates_per_step_final` (where set) over `updates_anneal_steps`.
    pub fn updates_owed(&self, steps: RangeInclusive<u64>) -> f64 {
        match self.updates_per_step_final {
            None => self.updates_per_step * steps.count() as f64,
            Some(rate_final) => steps
                .map(|step| {
                    linear_schedule(
                        self.updates_per_step,
                        rate_final,
                        self.updates_anneal_steps,
                        step,
                    )
                })
                .sum(),
        }
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.memory_size == 0 || self.report_every == 0 {
            return Err(ConfigError(
                "[train] memory_size and report_every must be positive".into(),
            ));
        }
        if !(self.updates_per_step >= 0.0 && self.updates_per_step.is_finite()) {
            return Err(ConfigError(format!(
                "[train] updates_per_step = {} must be a number ≥ 0",
                self.updates_per_step
            )));
        }
        let [first, last] = self.updates_anneal_steps;
        if self
            .updates_per_step_final
            .is_some_and(|rate| !(rate >= 0.0 && rate.is_finite()))
            || first > last
        {
            return Err(ConfigError(format!(
                "[train] updates_per_step_final must be a number ≥ 0 and updates_anneal_steps = \
                 [{first}, {last}] must not end before it starts"
            )));
        }
        if !(0.0..1.0).contains(&self.exploration_correlation) {
            return Err(ConfigError(format!(
                "[train] exploration_correlation = {} must lie in [0, 1)",
                self.exploration_correlation
            )));
        }
        if self.eval_every == 0 || self.checkpoint_every == 0 {
            return Err(ConfigError(
                "[train] eval_every and checkpoint_every must be positive".into(),
            ));
        }
        if !self.demonstrations.is_empty() && (self.env != EnvKind::Sim || self.delayed) {
            return Err(ConfigError(
                "[train] demonstrations are recorded drives of the racing env: they need \
                 env = \"sim\" and no delays (a recording does not know its delays)"
                    .into(),
            ));
        }
        Ok(())
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            env: EnvKind::Sim,
            delayed: false,
            steps: 60_000,
            start_steps: 5_000,
            updates_per_step: 2.0,
            updates_per_step_final: Some(1.0),
            updates_anneal_steps: [15_000, 15_000],
            exploration_correlation: 0.97,
            memory_size: 1_000_000,
            eval_every: 5_000,
            eval_episodes: 5,
            final_eval_episodes: 10,
            eval_start_lateral: 1.0,
            eval_start_heading: 5.0,
            checkpoint_every: 25_000,
            report_every: 1_000,
            demonstrations: Vec::new(),
        }
    }
}

/// What every network is built from: the input it reads, its hidden widths and its CNN.
#[derive(Clone, Debug, PartialEq)]
pub struct Architecture {
    pub input: InputShape,
    pub hidden: Vec<i64>,
    pub cnn: CnnShape,
    /// Layer normalisation in the critics' hidden layers.
    pub critic_layer_norm: bool,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_names_its_critics_where_they_are_not_the_twins() {
        let twins = LearnerConfig::default();
        assert_eq!(twins.describe(), "SAC");
        let redq = LearnerConfig {
            critics: 10,
            target_critics: 2,
            ..twins.clone()
        };
        assert_eq!(
            redq.describe(),
            "SAC with 10 critics (a random 2 in each target: REDQ)"
        );
        let ensemble = LearnerConfig {
            algorithm: Algorithm::Dcac,
            critics: 4,
            target_critics: 4,
            ..twins
        };
        assert_eq!(ensemble.describe(), "DCAC with 4 critics");
    }

    /// Each of `configs` fails `validate` with an error that names `key`.
    fn assert_each_refused_naming<C>(
        configs: &[C],
        validate: fn(&C) -> Result<(), ConfigError>,
        key: &str,
    ) {
        for config in configs {
            let error = validate(config).unwrap_err().0;
            assert!(error.contains(key), "{error}");
        }
    }

    #[test]
    fn updates_per_step_move_to_their_final_rate_over_the_anneal_steps_and_stay() {
        let constant = TrainConfig {
            updates_per_step: 0.5,
            ..TrainConfig::default()
        };
        assert_eq!(constant.updates_owed(1..=7), 3.5);
        let annealed = TrainConfig {
            updates_per_step: 2.0,
            updates_per_step_final: Some(1.0),
            updates_anneal_steps: [100, 200],
            ..TrainConfig::default()
        };
        assert_eq!(annealed.updates_owed(1..=100), 200.0);
        assert_eq!(annealed.updates_owed(150..=150), 1.5);
        assert_eq!(annealed.updates_owed(200..=209), 10.0);
        // Over the window the rate falls by 0.01 a step: 2 − 0.01·(t − 100) summed.
        let window: f64 = (101..=200).map(|t| 2.0 - 0.01 * (t - 100) as f64).sum();
        assert!((annealed.updates_owed(101..=200) - window).abs() < 1e-9);
        let switch = TrainConfig {
            updates_anneal_steps: [20_000, 20_000],
            ..annealed.clone()
        };
        assert_eq!(switch.updates_owed(19_999..=19_999), 2.0);
        assert_eq!(switch.updates_owed(20_000..=20_000), 1.0);
        let refused = [
            TrainConfig {
                updates_per_step_final: Some(-1.0),
                ..annealed.clone()
            },
            TrainConfig {
                updates_anneal_steps: [200, 100],
                ..annealed.clone()
            },
        ];
        assert_each_refused_naming(&refused, TrainConfig::validate, "updates_per_step_final");
        annealed.validate().unwrap();
    }

    #[test]
    fn tau_moves_from_tau_to_tau_final_over_the_anneal_window_and_stays() {
        let by_default = LearnerConfig::default();
        assert_eq!(by_default.target_rate(10_000, None), 0.002);
        assert_eq!(by_default.target_rate(23_333, None), 0.001);
        let by_default = TrainConfig::default();
        assert_eq!(by_default.updates_owed(5_001..=14_999), 2.0 * 9_999.0);
        assert_eq!(by_default.updates_owed(15_000..=60_000), 45_001.0);
        let constant = LearnerConfig {
            tau_final: None,
            ..LearnerConfig::default()
        };
        assert_eq!(constant.target_rate(0, None), 0.002);
        assert_eq!(constant.target_rate(1_000_000, Some(0)), 0.002);
        let annealed = LearnerConfig {
            tau_final: Some(0.001),
            tau_anneal_updates: [10_000, 20_000],
            tau_anneal_from: AnnealOrigin::Start,
            ..constant
        };
        let rate = |updates| annealed.target_rate(updates, None);
        assert_eq!(rate(0), 0.002);
        assert_eq!(rate(10_000), 0.002);
        assert!((rate(15_000) - 0.0015).abs() < 1e-12, "{}", rate(15_000));
        assert_eq!(rate(20_000), 0.001);
        assert_eq!(rate(50_000), 0.001);
        let switch = LearnerConfig {
            tau_anneal_updates: [7, 7],
            ..annealed.clone()
        };
        assert_eq!(
            (switch.target_rate(6, None), switch.target_rate(7, None)),
            (0.002, 0.001)
        );
        let refused = [
            LearnerConfig {
                tau_final: Some(1.5),
                ..annealed.clone()
            },
            LearnerConfig {
                tau_anneal_updates: [20_000, 10_000],
                ..annealed.clone()
            },
        ];
        assert_each_refused_naming(&refused, LearnerConfig::validate, "tau_final");
        annealed.validate().unwrap();
    }

    #[test]
    fn counted_from_the_first_lap_tau_waits_for_it_then_moves() {
        let from_the_lap = LearnerConfig {
            tau_final: Some(0.001),
            tau_anneal_updates: [0, 10_000],
            tau_anneal_from: AnnealOrigin::FirstLap,
            ..LearnerConfig::default()
        };
        let rate = |updates, first_lap| from_the_lap.target_rate(updates, first_lap);
        assert_eq!(rate(50_000, None), 0.002, "no lap yet: τ stays");
        assert_eq!(rate(7_000, Some(7_000)), 0.002);
        assert!((rate(12_000, Some(7_000)) - 0.0015).abs() < 1e-12);
        assert_eq!(rate(17_000, Some(7_000)), 0.001);
        assert_eq!(rate(90_000, Some(7_000)), 0.001);
        let parsed: LearnerConfig = toml::from_str("tau_anneal_from = \"first-lap\"").unwrap();
        assert_eq!(parsed.tau_anneal_from, AnnealOrigin::FirstLap);
        let typo = toml::from_str::<LearnerConfig>("tau_anneal_from = \"first_lap\"");
        assert!(typo.unwrap_err().to_string().contains("first-lap"));
    }
}
