//! The one TOML config file that drives every command: defaults for everything, unknown keys
//! refused with the key and the line, flags applied on top.

use std::path::Path;

use anyhow::Context;
use capture::{LidarConfig, StackConfig};
use control::KeyboardConfig;
use env::sim::RacingSettings;
use env::{
    DelayConfig, Env, EnvError, EnvKind, LiveConfig, Pipeline, RealTimeConfig, SimConfig, make_env,
};
use learn::device::DeviceChoice;
use learn::{LearnerConfig, TrainConfig};
use remote::RemoteConfig;
use reward::RewardConfig;
use serde::{Deserialize, Serialize};

/// Every setting rtrl reads, with its default.
#[derive(Clone, Debug, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Seed of every random draw (networks, environments, sampling).
    pub seed: u64,
    /// Where tensors live: `auto` (CUDA when available), `cpu`, `cuda` or `cuda:N`.
    pub device: DeviceChoice,
    /// The observation of the racing envs: `lidar` (speed + 4 scans, for an MLP) or `images`
    /// (4 grey 64×64 frames + speed, gear, rpm, for a CNN).
    pub pipeline: Pipeline,
    /// The real-time loop: time step, capture offset, timeout, action buffer, episode length.
    pub real_time: RealTimeConfig,
    /// The synthetic env: track, frame size, action delay, start spread.
    pub sim: SimConfig,
    /// The live game: profile (sim or trackmania), window, telemetry, reference path.
    pub live: LiveConfig,
    /// Random action and observation delays (for DCAC): constant, uniform or wifi laws.
    pub delays: DelayConfig,
    /// The pixel lidar.
    pub lidar: LidarConfig,
    /// The image pipeline's frame stack.
    pub images: StackConfig,
    /// The progress reward's constants.
    pub reward: RewardConfig,
    /// Keys of the keyboard controller.
    pub keyboard: KeyboardConfig,
    /// The learner: algorithm (sac, rtac, dcac), networks, learning rate, discount, entropy,
    /// batch.
    pub learner: LearnerConfig,
    /// The training run: budget, random steps first, update ratio, memory, evaluation,
    /// checkpoints, reports.
    pub train: TrainConfig,
    /// Training across machines: the NATS server, credentials, limits, batching, broadcasts.
    pub remote: RemoteConfig,
}

impl Config {
    /// Reads and validates a config file; every key it leaves out keeps its default.
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read config file {}", path.display()))?;
        Self::parse(&text).with_context(|| format!("invalid config file {}", path.display()))
    }

    pub fn parse(text: &str) -> anyhow::Result<Self> {
        let config: Self = toml::from_str(text)?;
        config.real_time.validate()?;
        config.learner.validate()?;
        config.train.validate()?;
        config.remote.validate()?;
        config.live.validate()?;
        config.images.validate()?;
        config.keyboard.validate()?;
        config.check_delays()?;
        Ok(config)
    }

    /// RTAC and DCAC need a total delay of at least one step, known for every stored step:
    /// a synthetic track without the delay wrapper has `[sim] action_delay`, a recorded
    /// demonstration none that is known.
    pub fn check_delays(&self) -> anyhow::Result<()> {
        let algorithm = self.learner.algorithm;
        if algorithm == learn::Algorithm::Sac || self.train.delayed {
            return Ok(());
        }
        if self.train.env == EnvKind::Sim && self.sim.action_delay == 0 {
            anyhow::bail!(
                "{} needs a total delay of at least one step, and [sim] action_delay = 0 \
                 applies each action before the next observation: use algorithm = \"sac\", \
                 action_delay ≥ 1 or [train] delayed = true",
                algorithm.name()
            );
        }
        if !self.train.demonstrations.is_empty() {
            anyhow::bail!(
                "{} needs each step's delays, and a recorded demonstration does not know them: \
                 use algorithm = \"sac\" with [train] demonstrations",
                algorithm.name()
            );
        }
        Ok(())
    }

    /// What the racing envs share, from this config.
    pub fn racing(&self) -> RacingSettings {
        RacingSettings {
            pipeline: self.pipeline,
            lidar: self.lidar.clone(),
            images: self.images.clone(),
            timing: self.real_time.clone(),
            reward: self.reward.clone(),
        }
    }

    /// The turn-based env of `[train]` (the synthetic track or the pendulum, delayed or not).
    pub fn make_env(&self, seed: u64) -> Result<Box<dyn Env>, EnvError> {
        let delays = self.train.delayed.then_some(&self.delays);
        make_env(self.train.env, &self.sim, &self.racing(), delays, seed)
    }

    /// The config of evaluation laps: starts spread by `[train] eval_start_*`.
    pub fn evaluation(&self) -> Self {
        let mut evaluation = self.clone();
        evaluation.sim.start_lateral = self.train.eval_start_lateral;
        evaluation.sim.start_heading = self.train.eval_start_heading;
        evaluation
    }

    /// The track, or `pendulum`, and ` (delayed)`.
    pub fn world_name(&self) -> String {
        let world = match self.train.env {
            EnvKind::Sim => self.sim.track.clone(),
            EnvKind::Pendulum => "pendulum".into(),
        };
        if self.train.delayed {
            format!("{world} (delayed)")
        } else {
            world
        }
    }

    /// The limit lap of the synthetic track the env drives, delayed or not; none for the
    /// pendulum.
    pub fn limit_lap_time(&self) -> Option<f64> {
        match self.train.env {
            EnvKind::Sim => learn::run_folder::limit_lap_time(&self.sim.track),
            EnvKind::Pendulum => None,
        }
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("the config is plain TOML data")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_file_means_defaults() {
        assert_eq!(Config::parse("").unwrap(), Config::default());
    }

    #[test]
    fn a_live_episode_is_as_long_as_a_synthetic_one_and_outlasts_a_first_lap() {
        // A live run's episodes were cut at 1,000 steps (50 s), 1.095 × classic's limit lap:
        // no first lap (60–86 s in the synthetic env) could finish.
        let config = Config::default();
        assert_eq!(config.real_time.ep_max_length, config.sim.ep_max_length);
        let episode_seconds = config.real_time.ep_max_length as f64 * config.real_time.time_step;
        let limit = learn::run_folder::limit_lap_time(&config.live.track).unwrap();
        assert!(
            episode_seconds >= 2.0 * limit,
            "{episode_seconds} s episodes on {}, whose limit lap is {limit:.2} s",
            config.live.track
        );
    }

    #[test]
    fn a_delayed_synthetic_run_keeps_its_tracks_limit_lap_and_the_pendulum_has_none() {
        let classic = Config::parse("[sim]\ntrack = \"classic\"").unwrap();
        let delayed = Config::parse("[sim]\ntrack = \"classic\"\n[train]\ndelayed = true").unwrap();
        assert_eq!(delayed.world_name(), "classic (delayed)");
        let limit = classic.limit_lap_time().unwrap();
        assert!((limit - 45.66).abs() < 0.01, "classic's limit lap: {limit}");
        assert_eq!(delayed.limit_lap_time(), Some(limit));
        let pendulum = Config::parse("[train]\nenv = \"pendulum\"").unwrap();
        assert_eq!(pendulum.limit_lap_time(), None);
    }

    #[test]
    fn printed_config_reads_back() {
        let mut config = Config {
            seed: 42,
            device: DeviceChoice::Cuda(1),
            ..Config::default()
        };
        config.lidar.beams = 7;
        config.images.side = 32;
        config.reward.look_ahead = 300;
        config.keyboard.layout = control::keyboard::Layout::Wasd;
        config.pipeline = Pipeline::Images;
        config.real_time = env::RealTimeConfig::default().at_rate(50.0);
        config.sim.track = "oval".into();
        config.live.profile = env::LiveProfile::Trackmania;
        config.live.path = Some("maps/a.path.json".into());
        config.delays.action = env::DelayLaw::Uniform { low: 0, high: 2 };
        config.learner.hidden = vec![64];
        config.learner.algorithm = learn::Algorithm::Dcac;
        config.train.steps = 5;
        assert_eq!(Config::parse(&config.to_toml()).unwrap(), config);
    }

    #[test]
    fn every_config_under_docs_parses() {
        let docs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("docs");
        let mut parsed = 0;
        for folder in ["configs", "experiments"] {
            for entry in std::fs::read_dir(docs.join(folder)).unwrap() {
                let path = entry.unwrap().path();
                if path.extension().is_some_and(|e| e == "toml") {
                    let text = std::fs::read_to_string(&path).unwrap();
                    Config::parse(&text).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
                    parsed += 1;
                }
            }
        }
        assert!(parsed > 10, "{parsed} configs");
    }

    #[test]
    fn unknown_key_is_named_with_its_line() {
        let err = Config::parse("seed = 1\nsed = 2\n").unwrap_err();
        let text = format!("{err:#}");
        assert!(text.contains("unknown field `sed`"), "{text}");
        assert!(text.contains("line 2"), "{text}");
    }

    #[test]
    fn rtac_and_dcac_without_a_delay_are_refused() {
        for algorithm in ["rtac", "dcac"] {
            let zero = format!("[learner]\nalgorithm = \"{algorithm}\"\n[sim]\naction_delay = 0\n");
            let err = format!("{:#}", Config::parse(&zero).unwrap_err());
            assert!(err.contains("action_delay = 0"), "{err}");
            // The delay wrapper's own delays are at least one step.
            assert!(Config::parse(&format!("{zero}[train]\ndelayed = true\n")).is_ok());
            let demonstrations = format!(
                "[learner]\nalgorithm = \"{algorithm}\"\n[train]\ndemonstrations = [\"d\"]\n"
            );
            let err = format!("{:#}", Config::parse(&demonstrations).unwrap_err());
            assert!(err.contains("demonstration"), "{err}");
        }
        assert!(
            Config::parse("[sim]\naction_delay = 0\n").is_ok(),
            "SAC needs no delay"
        );
    }

    #[test]
    fn the_critics_loss_is_huber_s_at_10_inf_is_the_squared_error_and_0_is_refused() {
        assert_eq!(Config::default().learner.huber_delta, 10.0);
        let squared = Config::parse("[learner]\nhuber_delta = inf\n").unwrap();
        assert_eq!(squared.learner.huber_delta, f64::INFINITY);
        assert_eq!(Config::parse(&squared.to_toml()).unwrap(), squared);
        let err = format!(
            "{:#}",
            Config::parse("[learner]\nhuber_delta = 0.0\n").unwrap_err()
        );
        assert!(err.contains("huber_delta"), "{err}");
    }

    #[test]
    fn unknown_nested_key_is_named() {
        let err = Config::parse("[lidar]\nbeam = 3\n").unwrap_err();
        assert!(
            format!("{err:#}").contains("unknown field `beam`"),
            "{err:#}"
        );
    }

    #[test]
    fn bad_pipeline_and_bad_timing_are_refused() {
        let err = Config::parse("pipeline = \"pixels\"").unwrap_err();
        assert!(
            format!("{err:#}").contains("unknown variant `pixels`"),
            "{err:#}"
        );
        let err = Config::parse("[real_time]\nobs_capture = 0.2\n").unwrap_err();
        assert!(
            format!("{err:#}").contains("obs_capture = 0.2 must lie between"),
            "{err:#}"
        );
    }

    /// Values that panicked where they were used (a `Duration` from a negative, infinite or
    /// too large number of seconds; an `Instant` plus a tap of 2⁶³ ms) or were refused only
    /// deep inside a command (`[images] side = 0`, by the CNN's builder): the config is now
    /// refused as it is read, with the key and the reason.
    #[test]
    fn values_that_would_panic_are_refused_with_the_key() {
        for (toml, reason) in [
            (
                "[real_time]\ntime_step = 1e300",
                "time_step = 1e300 must lie in (0, 60]",
            ),
            (
                "[real_time]\ntimeout_factor = 1e300",
                "timeout_factor = 1e300 must lie",
            ),
            (
                "[live]\ntelemetry_timeout = inf",
                "telemetry_timeout = inf must lie",
            ),
            (
                "[live]\ntelemetry_timeout = -1.0",
                "telemetry_timeout = -1.0 must lie",
            ),
            (
                "[live]\nstart_wait = -1.0",
                "start_wait = -1.0 must lie in [0, 600]",
            ),
            ("[live]\nstart_wait = 1e300", "start_wait = 1e300 must lie"),
            ("[live]\nstart_wait = nan", "start_wait = NaN must lie"),
            (
                "[images]\nside = 0",
                "[images] side = 0 must lie in 8 … 1024",
            ),
            ("[images]\ndepth = 0", "depth = 0 in 1 … 16"),
            (
                "[keyboard]\nhold_ms = 9223372036854775807",
                "[keyboard] hold_ms = 9223372036854775807",
            ),
            (
                "[keyboard]\nhold_ms = 0",
                "hold_ms = 0 must lie in 1 … 5000",
            ),
            ("[remote]\nbatch_seconds = 1e300", "batch_seconds = 1e300"),
            ("[remote]\nbackoff_max = inf", "backoff_max = inf,"),
            (
                "[train]\nexploration_correlation = 1.0",
                "exploration_correlation = 1 must lie in [0, 1)",
            ),
        ] {
            let err = Config::parse(toml).expect_err(toml);
            assert!(format!("{err:#}").contains(reason), "{toml}: {err:#}");
        }
    }

    #[test]
    fn a_target_subset_larger_than_the_ensemble_is_refused() {
        let err = Config::parse("[learner]\ncritics = 10\ntarget_critics = 11\n").unwrap_err();
        assert!(
            format!("{err:#}").contains("target_critics = 11 must lie in 1 … critics = 10"),
            "{err:#}"
        );
        let redq = Config::parse("[learner]\ncritics = 10\ntarget_critics = 2\n").unwrap();
        assert_eq!((redq.learner.critics, redq.learner.target_critics), (10, 2));
    }

    #[test]
    fn bad_device_says_what_is_allowed() {
        let err = Config::parse("device = \"gpu\"").unwrap_err();
        assert!(
            format!("{err:#}").contains("use auto, cpu, cuda or cuda:N"),
            "{err:#}"
        );
    }
}
