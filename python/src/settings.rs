//! The settings of a Python env: the env sections of an rtrl config file, with the keyword
//! arguments of `rtrl.make` on top. An rtrl config file is taken whole: the sections only
//! other commands read (`[learner]`, `[train]`, …) are allowed and left alone, except `[train]
//! delayed`, which wraps the env in its delays as `rtrl train` does.

use capture::{LidarConfig, StackConfig};
use control::KeyboardConfig;
use env::sim::RacingSettings;
use env::{DelayConfig, LiveConfig, Pipeline, RealTimeConfig, SimConfig};
use serde::Deserialize;

/// The sections of rtrl's config that make an env, with rtrl's defaults.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvSettings {
    pub pipeline: Pipeline,
    pub real_time: RealTimeConfig,
    pub sim: SimConfig,
    pub live: LiveConfig,
    pub delays: DelayConfig,
    pub lidar: LidarConfig,
    pub images: StackConfig,
    pub reward: reward::RewardConfig,
    pub keyboard: KeyboardConfig,
    pub train: TrainSection,
    // Read by rtrl's other commands; an env has no use for them.
    seed: Option<toml::Value>,
    device: Option<toml::Value>,
    learner: Option<toml::Value>,
    remote: Option<toml::Value>,
}

/// `[train]`: only `delayed` concerns an env; every other key is the trainer's.
#[derive(Clone, Debug, Default, Deserialize)]
pub struct TrainSection {
    #[serde(default)]
    pub delayed: bool,
}

impl EnvSettings {
    /// The settings of `file` (its text, named `name` in errors) with `overrides` (a JSON
    /// object of sections) on top, checked as `rtrl` checks its config.
    pub fn read(name: &str, file: &str, overrides: &str) -> Result<Self, String> {
        // Read alone first, so that a mistake in the file is named with its line.
        toml::from_str::<Self>(file).map_err(|e| format!("invalid config file {name}: {e}"))?;
        let mut merged: toml::Table = toml::from_str(file).map_err(|e| e.to_string())?;
        let overrides: serde_json::Value =
            serde_json::from_str(overrides).map_err(|e| format!("bad settings: {e}"))?;
        let overrides = toml::Value::try_from(overrides)
            .map_err(|e| format!("settings that TOML cannot hold: {e}"))?;
        let toml::Value::Table(overrides) = overrides else {
            return Err("settings must be a mapping of sections".into());
        };
        merge(&mut merged, overrides);
        let settings: Self = toml::Value::Table(merged)
            .try_into()
            .map_err(|e: toml::de::Error| format!("invalid settings: {}", e.message()))?;
        settings.validate()?;
        Ok(settings)
    }

    fn validate(&self) -> Result<(), String> {
        self.real_time.validate().map_err(|e| e.to_string())?;
        self.live.validate().map_err(|e| e.to_string())?;
        self.images.validate().map_err(|e| e.to_string())?;
        self.keyboard
            .validate()
            .map_err(|e| format!("[keyboard] {e}"))?;
        Ok(())
    }

    /// What the racing envs share (as rtrl's `Config::racing`).
    pub fn racing(&self) -> RacingSettings {
        RacingSettings {
            pipeline: self.pipeline,
            lidar: self.lidar.clone(),
            images: self.images.clone(),
            timing: self.real_time.clone(),
            reward: self.reward.clone(),
        }
    }
}

/// Puts `overrides` into `base`, table into table, so that `sim={"track": "oval"}` keeps the
/// file's other `[sim]` keys.
fn merge(base: &mut toml::Table, overrides: toml::Table) {
    for (key, value) in overrides {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(inner)), toml::Value::Table(value)) => merge(inner, value),
            (_, value) => {
                base.insert(key, value);
            }
        }
    }
}
