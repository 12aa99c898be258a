//! The live racing world for [`RealTimeEnv`](super::RealTimeEnv): window capture, a
//! controller, the telemetry feed, the progress reward and an observation builder — for
//! TrackMania and for the `rtrl sim` window, with the same code and a different profile.

use std::path::PathBuf;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use capture::{CaptureMethod, Frame, WindowCapture};
use control::{Action, Controller, KeyboardConfig, KeyboardController};
use reward::{ProgressReward, Received, ReferencePath, TelemetryClient, TelemetryError};
use serde::{Deserialize, Serialize};

use super::observation::{ObservationBuilder, Pipeline};
use super::realtime::{Observed, RealTimeInterface, RunningStats};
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

    /// The window size each pipeline expects.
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

    /// What to check when the telemetry feed is silent at the start.
    fn feed_hint(self) -> &'static str {
        match self {
            Self::Sim => "is `rtrl sim` running, with its telemetry on this address?",
            Self::Trackmania => {
                "is TrackMania running with OpenPlanet and the rtrl plugin loaded (F3 → \
                 Developer → Load plugin → rtrl telemetry; its log says `waiting for a client \
                 on 127.0.0.1:9000`), and is a map being driven (the feed is silent in menus)?"
            }
        }
    }
}

impl std::str::FromStr for LiveProfile {
    type Err = String;

    fn from_str(name: &str) -> Result<Self, String> {
        match name {
            "sim" => Ok(Self::Sim),
            "trackmania" => Ok(Self::Trackmania),
            other => Err(format!(
                "no live profile {other:?}: sim (the rtrl sim window) or trackmania"
            )),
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
    /// The map's reference path (`rtrl record` writes one). With the sim profile it may be
    /// left out: the autopilot's lap of `track` is used; with trackmania it defaults to the
    /// `map`'s file, `tracks/paths/MAP.path.json`.
    pub path: Option<PathBuf>,
    /// The TrackMania map driven (names its default path file).
    pub map: Option<String>,
    /// The track the `rtrl sim` window shows (sim profile, for its demonstration).
    pub track: String,
    pub capture: CaptureMethod,
    pub controller: ControllerKind,
    /// Seconds without a fresh telemetry frame before the env fails.
    pub telemetry_timeout: f64,
    /// A telemetry frame older than this (seconds) is stale: no observation is built from it;
    /// every key goes up and the step waits (up to `telemetry_timeout`) for a newer frame.
    pub telemetry_stale: f64,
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
            map: None,
            track: "classic".into(),
            capture: CaptureMethod::Auto,
            controller: ControllerKind::Keyboard,
            telemetry_timeout: 10.0,
            telemetry_stale: 0.5,
            start_wait: None,
        }
    }
}

impl LiveConfig {
    /// The longest telemetry silence and start wait one may configure, seconds.
    pub const MAX_WAIT: f64 = 600.0;

    pub fn validate(&self) -> Result<(), EnvError> {
        let wait = |x: f64| (0.0..=Self::MAX_WAIT).contains(&x);
        if !(wait(self.telemetry_timeout) && self.telemetry_timeout > 0.0) {
            return Err(EnvError::Setup(format!(
                "[live] telemetry_timeout = {:?} must lie in (0, {}] seconds",
                self.telemetry_timeout,
                Self::MAX_WAIT
            )));
        }
        if !(self.telemetry_stale > 0.0 && self.telemetry_stale <= self.telemetry_timeout) {
            return Err(EnvError::Setup(format!(
                "[live] telemetry_stale = {:?} must lie in (0, telemetry_timeout = {:?}] seconds",
                self.telemetry_stale, self.telemetry_timeout
            )));
        }
        if let Some(start_wait) = self.start_wait.filter(|&x| !wait(x)) {
            return Err(EnvError::Setup(format!(
                "[live] start_wait = {start_wait:?} must lie in [0, {}] seconds",
                Self::MAX_WAIT
            )));
        }
        Ok(())
    }

    pub fn window_title(&self) -> &str {
        self.window
            .as_deref()
            .unwrap_or(self.profile.window_title())
    }

    /// Where `rtrl record --map MAP` writes a map's path, and where the trackmania profile
    /// looks for it.
    pub fn map_path(map: &str) -> PathBuf {
        PathBuf::from(format!("tracks/paths/{map}.path.json"))
    }

    /// The reward's path: the configured file, the map's, or for the sim profile the
    /// autopilot's lap.
    pub fn reference_path(&self) -> Result<ReferencePath, EnvError> {
        match (&self.path, &self.map, self.profile) {
            (Some(path), _, _) => Ok(ReferencePath::load(path)?),
            (None, _, LiveProfile::Sim) => {
                super::sim::reference_path(&Arc::new(tracks::find(&self.track)?))
            }
            (None, Some(map), LiveProfile::Trackmania) => {
                let path = Self::map_path(map);
                if !path.exists() {
                    return Err(EnvError::Setup(format!(
                        "no reference path for map {map:?} at {}: drive one lap of it with \
                         `rtrl record --map {map}` first",
                        path.display()
                    )));
                }
                Ok(ReferencePath::load(&path)?)
            }
            (None, None, LiveProfile::Trackmania) => Err(EnvError::Setup(
                "no reference path for the map: drive one lap with `rtrl record --map MAP` \
                 and set `map = \"MAP\"` (or `path`) in [live]"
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

/// A live game as a [`RealTimeInterface`]: the controls and the sight are locked apart, so
/// a control never waits for a capture.
pub struct LiveRacing {
    controller: Mutex<Box<dyn Controller + Send>>,
    sight: Mutex<Sight>,
    telemetry: TelemetryClient,
    telemetry_timeout: Duration,
    telemetry_stale: Duration,
    start_wait: Duration,
}

/// What observing needs: the window, the observation builder, the reward and their timings.
struct Sight {
    window: WindowCapture,
    observer: ObservationBuilder,
    reward: ProgressReward,
    timings: ObserveTimings,
}

/// How long the parts of an observation take, seconds.
#[derive(Clone, Copy, Debug, Default)]
pub struct ObserveTimings {
    /// Grabbing the window's pixels.
    pub capture: RunningStats,
    /// The lidar (or the image stack) and the rest of the observation.
    pub observation: RunningStats,
}

impl ObserveTimings {
    /// The mean of each part, in milliseconds.
    pub fn report(&self) -> ObserveReport {
        ObserveReport {
            window_capture_ms: self.capture.mean() * 1e3,
            observation_ms: self.observation.mean() * 1e3,
        }
    }
}

/// [`ObserveTimings`] summed up (`rtrl bench --live`, a live run's `live.json`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ObserveReport {
    pub window_capture_ms: f64,
    /// The lidar (or the image stack) and the rest of the observation.
    pub observation_ms: f64,
}

fn lock<T>(mutex: &Mutex<T>) -> MutexGuard<'_, T> {
    mutex.lock().unwrap_or_else(|e| e.into_inner())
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
        if let Err(error) = telemetry.wait_newer(0, telemetry_timeout) {
            return Err(EnvError::Setup(format!(
                "{error}; {}",
                config.profile.feed_hint()
            )));
        }
        let path = config.reference_path()?;
        let observer = ObservationBuilder::new(
            settings.pipeline,
            &settings.lidar,
            &settings.images,
            size.0 as usize,
            size.1 as usize,
        )?;
        Ok(Self {
            controller: Mutex::new(controller(config.controller, keyboard)?),
            sight: Mutex::new(Sight {
                window,
                observer,
                reward: ProgressReward::new(&path, settings.reward.clone()),
                timings: ObserveTimings::default(),
            }),
            telemetry,
            telemetry_timeout,
            telemetry_stale: Duration::from_secs_f64(config.telemetry_stale),
            start_wait: Duration::from_secs_f64(
                config.start_wait.unwrap_or(config.profile.start_wait()),
            ),
        })
    }

    /// The newest telemetry frame if it is fresh. A stale one (a feed gone quiet, connected
    /// or not) is not used: every key goes up at once, and a newer frame has
    /// `telemetry_timeout` to come (the step times out meanwhile) before the env fails.
    fn fresh_telemetry(&self) -> Result<Received, EnvError> {
        let latest = self.telemetry.latest();
        if let Some(received) = latest.filter(|r| r.age() < self.telemetry_stale) {
            return Ok(received);
        }
        lock(&self.controller).release_all()?;
        let newest_sequence = latest.map_or(0, |r| r.sequence);
        Ok(self
            .telemetry
            .wait_newer(newest_sequence, self.telemetry_timeout)?)
    }

    /// Waits for a frame sent after `since` that shows the car back at the start.
    fn wait_for_start(&self, since: Instant) -> Result<(), EnvError> {
        let deadline = since + self.telemetry_timeout;
        let mut sequence = self.telemetry.latest().map_or(0, |r| r.sequence);
        let mut last_seen: Option<Received> = None;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let received = match self.telemetry.wait_newer(sequence, left) {
                Ok(received) => received,
                Err(e @ TelemetryError::Silent { .. }) => {
                    let seen = match last_seen {
                        Some(r) => format!(
                            "the car is {:.1} m along at {:.1} km/h in the newest frame ({:.1} s old)",
                            r.telemetry.distance,
                            r.telemetry.speed,
                            r.age().as_secs_f64()
                        ),
                        None => e.to_string(),
                    };
                    return Err(EnvError::Setup(format!(
                        "the car did not respawn within {:.0} s (is the game window focused?): {seen}",
                        self.telemetry_timeout.as_secs_f64()
                    )));
                }
                Err(other) => return Err(other.into()),
            };
            sequence = received.sequence;
            let t = received.telemetry;
            if received.received_at > since && t.distance < 1.0 && t.speed.abs() < 1.0 {
                return Ok(());
            }
            last_seen = Some(received);
        }
    }

    /// The window's pixels and the newest telemetry.
    fn capture(&self, sight: &mut Sight) -> Result<(Frame, Received), EnvError> {
        let began = Instant::now();
        let frame = sight.window.capture()?;
        sight.timings.capture.push(began.elapsed().as_secs_f64());
        Ok((frame, self.fresh_telemetry()?))
    }

    /// How long capturing and building observations took so far.
    pub fn timings(&self) -> ObserveTimings {
        lock(&self.sight).timings
    }
}

impl RealTimeInterface for LiveRacing {
    fn observation_space(&self) -> ObservationSpace {
        lock(&self.sight).observer.space()
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace { dim: 3 }
    }

    fn default_action(&self) -> Vec<f32> {
        vec![0.0; 3]
    }

    fn send_control(&self, action: &[f32]) -> Result<(), EnvError> {
        Ok(lock(&self.controller).apply(Action::new(action[0], action[1], action[2]))?)
    }

    fn reset(&self, _seed: Option<u64>) -> Result<(Observation, Info), EnvError> {
        let respawned = {
            let mut controller = lock(&self.controller);
            controller.release_all()?;
            let respawned = Instant::now();
            controller.respawn()?;
            respawned
        };
        self.wait_for_start(respawned)?;
        std::thread::sleep(self.start_wait);
        let mut sight = lock(&self.sight);
        sight.reward.reset();
        let (frame, received) = self.capture(&mut sight)?;
        let observation = sight.observer.reset(&frame, &received.telemetry)?;
        let info = Info {
            path_index: Some(sight.reward.index()),
            position: Some(received.telemetry.position()),
            ..Info::default()
        };
        Ok((observation, info))
    }

    fn observe(&self) -> Result<Observed, EnvError> {
        let mut sight = lock(&self.sight);
        let (frame, received) = self.capture(&mut sight)?;
        let telemetry = received.telemetry;
        let began = Instant::now();
        let observation = sight.observer.observe(&frame, &telemetry)?;
        sight
            .timings
            .observation
            .push(began.elapsed().as_secs_f64());
        let position = telemetry.position();
        let reward = sight.reward.step(position, telemetry.is_finished());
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

    fn wait(&self) -> Result<(), EnvError> {
        Ok(lock(&self.controller).release_all()?)
    }
}
