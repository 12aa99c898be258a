//! The live racing world for [`RealTimeEnv`](super::RealTimeEnv): window capture, a
//! controller, the telemetry feed, the progress reward and an observation builder — for
//! TrackMania and for the `rtrl sim` window, with the same code and a different profile.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use capture::{CaptureMethod, Frame, WindowCapture};
use control::{Action, Controller, KeyboardConfig, KeyboardController};
use reward::{DemoPath, ProgressReward, Received, TelemetryClient, TelemetryError};
use serde::{Deserialize, Serialize};
use tracks::Track;

use super::observation::{Observer, Pipeline};
use super::realtime::{Observed, RealTimeInterface};
use super::sim::RacingSettings;
use super::{ActionSpace, EnvError, Info, Observation, ObservationSpace};

/// Which game the live loop drives.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum LiveProfile {
    /// The `rtrl sim` window.
    #[default]
    Sim,
    /// TrackMania 2020 with rtrl's (or the reference system's) OpenPlanet plugin.
    Trackmania,
}

impl LiveProfile {
    pub fn window_title(self) -> &'static str {
        match self {
            Self::Sim => tracks::game::WINDOW_TITLE,
            Self::Trackmania => "Trackmania",
        }
    }

    /// The window size each pipeline expects (DESIGN.md §5).
    pub fn window_size(self, pipeline: Pipeline) -> (u32, u32) {
        match pipeline {
            Pipeline::Lidar => (958, 488),
            Pipeline::Images => (256, 128),
        }
    }

    /// Seconds from the car being back on the start to being able to drive (TrackMania's
    /// countdown after a respawn; the sim starts at once).
    pub fn start_wait(self) -> f64 {
        match self {
            Self::Sim => 0.0,
            Self::Trackmania => 1.5,
        }
    }
}

/// What drives the game.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ControllerKind {
    #[default]
    Keyboard,
    /// A virtual Xbox 360 pad (Windows, ViGEmBus driver).
    Gamepad,
}

/// `[live]` in the config.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct LiveConfig {
    pub profile: LiveProfile,
    /// Window title to capture (default: the profile's).
    pub window: Option<String>,
    /// The telemetry feed.
    pub telemetry: String,
    /// The map's demonstration path (`rtrl record` writes one). With the sim profile it may be
    /// left out: the autopilot's lap of `track` is used.
    pub path: Option<PathBuf>,
    /// The track the `rtrl sim` window shows (sim profile, for its demonstration).
    pub track: String,
    pub capture: CaptureMethod,
    pub controller: ControllerKind,
    /// Seconds without a fresh telemetry frame before the env fails.
    pub telemetry_timeout: f64,
    /// Seconds from the respawn to the start (default: the profile's).
    pub start_wait: Option<f64>,
}

impl Default for LiveConfig {
    fn default() -> Self {
        Self {
            profile: LiveProfile::Sim,
            window: None,
            telemetry: "127.0.0.1:9000".into(),
            path: None,
            track: "classic".into(),
            capture: CaptureMethod::Auto,
            controller: ControllerKind::Keyboard,
            telemetry_timeout: 10.0,
            start_wait: None,
        }
    }
}

impl LiveConfig {
    pub fn window_title(&self) -> &str {
        self.window
            .as_deref()
            .unwrap_or(self.profile.window_title())
    }

    /// The reward's path: the configured file, or for the sim profile the autopilot's lap.
    pub fn demonstration(&self) -> Result<DemoPath, EnvError> {
        match (&self.path, self.profile) {
            (Some(path), _) => Ok(DemoPath::load(path)?),
            (None, LiveProfile::Sim) => {
                super::sim::demonstration(&Arc::new(Track::find(&self.track)?))
            }
            (None, LiveProfile::Trackmania) => Err(EnvError::Setup(
                "no demonstration path for the map: drive one lap with `rtrl record --out \
                 MAP.path.json` and set `path` in [live]"
                    .into(),
            )),
        }
    }
}

fn controller(
    kind: ControllerKind,
    keyboard: &KeyboardConfig,
) -> Result<Box<dyn Controller + Send>, EnvError> {
    match kind {
        ControllerKind::Keyboard => Ok(Box::new(KeyboardController::new(keyboard)?)),
        #[cfg(windows)]
        ControllerKind::Gamepad => Ok(Box::new(control::GamepadController::new(keyboard.hold_ms)?)),
        #[cfg(not(windows))]
        ControllerKind::Gamepad => Err(EnvError::Setup(
            "the virtual gamepad needs Windows and the ViGEmBus driver; use controller = \
             \"keyboard\""
                .into(),
        )),
    }
}

/// A live game as a [`RealTimeInterface`].
pub struct LiveRacing {
    window: WindowCapture,
    controller: Box<dyn Controller + Send>,
    telemetry: TelemetryClient,
    reward: ProgressReward,
    observer: Observer,
    telemetry_timeout: Duration,
    start_wait: Duration,
}

impl LiveRacing {
    /// Finds the window, checks the feed and the path, takes the controls. Each missing piece
    /// fails with what to do about it.
    pub fn connect(
        config: &LiveConfig,
        settings: &RacingSettings,
        keyboard: &KeyboardConfig,
    ) -> Result<Self, EnvError> {
        let size = config.profile.window_size(settings.pipeline);
        let window = WindowCapture::open(config.window_title(), Some(size), config.capture)?;
        let telemetry_timeout = Duration::from_secs_f64(config.telemetry_timeout.max(0.1));
        let telemetry = TelemetryClient::connect(&config.telemetry)?;
        telemetry.wait_newer(0, telemetry_timeout)?;
        let path = config.demonstration()?;
        let observer = Observer::new(
            settings.pipeline,
            &settings.lidar,
            &settings.images,
            size.0 as usize,
            size.1 as usize,
        )?;
        Ok(Self {
            window,
            controller: controller(config.controller, keyboard)?,
            telemetry,
            reward: ProgressReward::new(&path, settings.reward.clone()),
            observer,
            telemetry_timeout,
            start_wait: Duration::from_secs_f64(
                config.start_wait.unwrap_or(config.profile.start_wait()),
            ),
        })
    }

    /// The newest telemetry frame, if it is fresh.
    fn fresh_telemetry(&self) -> Result<Received, EnvError> {
        match self.telemetry.latest() {
            Some(received) if received.age() < self.telemetry_timeout => Ok(received),
            Some(received) => Ok(self
                .telemetry
                .wait_newer(received.sequence, self.telemetry_timeout)?),
            None => Ok(self.telemetry.wait_newer(0, self.telemetry_timeout)?),
        }
    }

    /// Waits for a frame sent after `since` that shows the car back at the start.
    fn wait_for_start(&self, since: Instant) -> Result<(), EnvError> {
        let deadline = since + self.telemetry_timeout;
        let mut sequence = self.telemetry.latest().map_or(0, |r| r.sequence);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let received = self
                .telemetry
                .wait_newer(sequence, left)
                .map_err(|e| match e {
                    TelemetryError::Silent { .. } => EnvError::Setup(format!(
                        "the car did not respawn within {:.0} s (is the game window focused?): {e}",
                        self.telemetry_timeout.as_secs_f64()
                    )),
                    other => other.into(),
                })?;
            sequence = received.sequence;
            let t = received.telemetry;
            if received.received_at > since && t.distance < 1.0 && t.speed.abs() < 1.0 {
                return Ok(());
            }
        }
    }

    fn capture(&mut self) -> Result<(Frame, Received), EnvError> {
        let frame = self.window.capture()?;
        Ok((frame, self.fresh_telemetry()?))
    }
}

impl RealTimeInterface for LiveRacing {
    fn observation_space(&self) -> ObservationSpace {
        self.observer.space()
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace { dim: 3 }
    }

    fn default_action(&self) -> Vec<f32> {
        vec![0.0; 3]
    }

    fn send_control(&mut self, action: &[f32]) -> Result<(), EnvError> {
        Ok(self
            .controller
            .apply(Action::new(action[0], action[1], action[2]))?)
    }

    fn reset(&mut self, _seed: Option<u64>) -> Result<(Observation, Info), EnvError> {
        self.controller.release_all()?;
        let respawned = Instant::now();
        self.controller.respawn()?;
        self.wait_for_start(respawned)?;
        std::thread::sleep(self.start_wait);
        self.reward.reset();
        let (frame, received) = self.capture()?;
        let observation = self.observer.reset(&frame, &received.telemetry)?;
        let info = Info {
            path_index: Some(self.reward.index()),
            position: Some(received.telemetry.position()),
            ..Info::default()
        };
        Ok((observation, info))
    }

    fn observe(&mut self) -> Result<Observed, EnvError> {
        let (frame, received) = self.capture()?;
        let telemetry = received.telemetry;
        let observation = self.observer.observe(&frame, &telemetry)?;
        let position = telemetry.position();
        let reward = self.reward.step(position, telemetry.is_finished());
        let lap_time = telemetry
            .is_finished()
            .then(|| received.game_time_ms.map(|ms| f64::from(ms) / 1000.0))
            .flatten();
        Ok(Observed {
            observation,
            reward: reward.total,
            terminated: reward.end.is_some(),
            info: Info {
                end: reward.end,
                path_index: Some(reward.index),
                position: Some(position),
                lap_time,
                delays: None,
            },
        })
    }

    fn wait(&mut self) -> Result<(), EnvError> {
        Ok(self.controller.release_all()?)
    }
}
