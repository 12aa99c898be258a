//! The synthetic world as a turn-based env at the live loop's time step: the same observation
//! builders, the same reward (fed by the world's telemetry) and the same action buffer, and by
//! default the live loop's one-step action delay, so that what it teaches transfers.

use std::collections::VecDeque;
use std::sync::Arc;

use capture::{LidarConfig, RgbaPixels, StackConfig};
use control::Action;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use reward::{ProgressReward, ReferencePath, RewardConfig};
use serde::{Deserialize, Serialize};
use tracks::render::Renderer;
use tracks::{Autopilot, CarParams, StartSpread, Track, World};

use super::observation::{ActionBuffer, ObservationBuilder, Pipeline};
use super::realtime::RealTimeConfig;
use super::{
    ActionSpace, Delays, Env, EnvError, Info, Observation, ObservationSpace, Step, check_action,
};

/// Metres between the reference path's points.
const PATH_SPACING: f64 = 0.1;
/// Longest autopilot lap tried when making a track's demonstration.
const DEMONSTRATION_SECONDS: f64 = 900.0;

/// The synthetic env's own settings (`[sim]` in the config).
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// A built-in track (classic, oval, technical, long), generated-SEED, or a .toml file.
    pub track: String,
    /// The frame the observation is taken from; the lidar scales with it.
    pub width: usize,
    pub height: usize,
    /// Steps from choosing an action to the world applying it (1: as in the live loop, where a
    /// step's observation is captured before its action is chosen).
    pub action_delay: usize,
    /// How the world takes the actions: as a gamepad gives them, or as the keyboard does.
    pub controls: Controls,
    /// Largest sideways offset of a seeded start, metres.
    pub start_lateral: f64,
    /// Largest heading error of a seeded start, degrees.
    pub start_heading: f64,
    /// Steps after which an episode is truncated: 2000, as the live loop's, because a
    /// learner's first laps of `classic` take 60–80 s (1200–1600 steps at 20 Hz).
    pub ep_max_length: usize,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            track: "classic".into(),
            width: 256,
            height: 128,
            action_delay: 1,
            controls: Controls::Analog,
            start_lateral: 0.0,
            start_heading: 0.0,
            ep_max_length: 2000,
        }
    }
}

impl SimConfig {
    /// The frame's size, the episode's length and the start's spread within what the world
    /// can draw and drive.
    pub fn validate(&self) -> Result<(), EnvError> {
        let sides = 16..=4096;
        if !sides.contains(&self.width) || !sides.contains(&self.height) {
            return Err(EnvError::Setup(format!(
                "[sim] width {} and height {}: each from 16 to 4096 pixels",
                self.width, self.height
            )));
        }
        if self.ep_max_length == 0 {
            return Err(EnvError::Setup(
                "[sim] ep_max_length must be positive".into(),
            ));
        }
        let lateral = (0.0..=100.0).contains(&self.start_lateral);
        let heading = (0.0..=180.0).contains(&self.start_heading);
        if !lateral || !heading {
            return Err(EnvError::Setup(format!(
                "[sim] start_lateral {} (metres, 0 to 100) and start_heading {} (degrees, 0 to \
                 180)",
                self.start_lateral, self.start_heading
            )));
        }
        Ok(())
    }
}

/// How the synthetic world takes actions.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Controls {
    /// Proportional gas, brake and steering, as a gamepad's triggers and stick give them.
    #[default]
    Analog,
    /// Full gas, brake and lock or none, as the keyboard controller gives them
    /// ([`Action::through_keyboard`]): train with these a policy that will drive a game
    /// through the keyboard.
    Keyboard,
}

impl Controls {
    /// What the world gets of a chosen action.
    fn apply(self, action: Action) -> Action {
        match self {
            Controls::Analog => action,
            Controls::Keyboard => action.through_keyboard(),
        }
    }
}

/// What the racing envs share: which observation, its settings, the loop and the reward.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RacingSettings {
    pub pipeline: Pipeline,
    pub lidar: LidarConfig,
    pub images: StackConfig,
    pub timing: RealTimeConfig,
    pub reward: RewardConfig,
}

/// The synthetic world stepped one time step per call, as fast as the CPU allows.
pub struct SimEnv {
    world: World,
    renderer: Renderer,
    /// Full frame for the image pipeline (the lidar shades only the pixels it reads).
    frame: Vec<u8>,
    observer: ObservationBuilder,
    reward: ProgressReward,
    actions: ActionBuffer,
    /// The action applied during the previous step, then those chosen but not applied yet.
    queue: VecDeque<Action>,
    timing: RealTimeConfig,
    action_delay: usize,
    controls: Controls,
    ep_max_length: usize,
    steps: usize,
    over: bool,
    rng: ChaCha8Rng,
}

impl SimEnv {
    pub fn new(config: &SimConfig, settings: &RacingSettings, seed: u64) -> Result<Self, EnvError> {
        config.validate()?;
        settings.timing.validate()?;
        let track = Arc::new(tracks::find(&config.track)?);
        let world =
            World::new(track.clone(), CarParams::default()).with_start_spread(StartSpread {
                lateral: config.start_lateral,
                heading: config.start_heading.to_radians(),
            });
        let path = reference_path(&track)?;
        let observer = ObservationBuilder::new(
            settings.pipeline,
            &settings.lidar,
            &settings.images,
            config.width,
            config.height,
        )?;
        let frame = match settings.pipeline {
            Pipeline::Lidar => Vec::new(),
            Pipeline::Images => vec![0; 4 * config.width * config.height],
        };
        Ok(Self {
            renderer: Renderer::standard(&track, config.width, config.height),
            world,
            frame,
            observer,
            reward: ProgressReward::new(&path, settings.reward.clone()),
            actions: ActionBuffer::new(settings.timing.act_buf_len, 3),
            queue: VecDeque::with_capacity(config.action_delay + 2),
            timing: settings.timing.clone(),
            action_delay: config.action_delay,
            controls: config.controls,
            ep_max_length: config.ep_max_length,
            steps: 0,
            over: true,
            rng: ChaCha8Rng::seed_from_u64(seed),
        })
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    /// The constant delays of [`SimConfig::action_delay`] = d: an observation is fresh (ω = 0)
    /// and shows the action chosen d steps before it (α = d) — none of the d newest in its
    /// buffer; the world applies next the one chosen d − 1 steps before (κ).
    fn known_delays(&self) -> Delays {
        Delays {
            omega: 0,
            alpha: self.action_delay,
            kappa: self.action_delay.saturating_sub(1),
        }
    }

    fn observe(&mut self, first: bool) -> Result<Observation, EnvError> {
        let telemetry = self.world.telemetry();
        let pose = self.world.pose();
        match self.observer.pipeline() {
            Pipeline::Lidar => {
                let view = self.renderer.view(pose);
                if first {
                    self.observer.reset(&view, &telemetry)
                } else {
                    self.observer.observe(&view, &telemetry)
                }
            }
            Pipeline::Images => {
                self.renderer.render(pose, &mut self.frame);
                let pixels =
                    RgbaPixels::new(&self.frame, self.renderer.width(), self.renderer.height());
                if first {
                    self.observer.reset(&pixels, &telemetry)
                } else {
                    self.observer.observe(&pixels, &telemetry)
                }
            }
        }
    }
}

/// The track's reference path: the autopilot's lap, recorded from the world's telemetry
/// and resampled as `rtrl record` does.
pub fn reference_path(track: &Arc<Track>) -> Result<ReferencePath, EnvError> {
    let mut world = World::new(track.clone(), CarParams::default());
    let positions = Autopilot::new(&world)
        .record_lap(&mut world, DEMONSTRATION_SECONDS)
        .ok_or_else(|| {
            EnvError::Setup(format!(
                "the autopilot cannot finish track {} to record its demonstration",
                track.name
            ))
        })?;
    Ok(ReferencePath::resample(
        &positions,
        PATH_SPACING,
        &format!("rtrl autopilot, track {}", track.name),
    )?)
}

impl Env for SimEnv {
    fn observation_space(&self) -> ObservationSpace {
        self.actions.extend_space(self.observer.space())
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace { dim: 3 }
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<(Observation, Info), EnvError> {
        let seed = seed.unwrap_or_else(|| self.rng.next_u64());
        self.world.reset_with_seed(seed);
        self.reward.reset();
        self.actions.reset(&[0.0; 3]);
        self.queue.clear();
        self.queue.extend(std::iter::repeat_n(
            Action::default(),
            self.action_delay + 1,
        ));
        self.steps = 0;
        self.over = false;
        let mut observation = self.observe(true)?;
        self.actions.append_to(&mut observation);
        let info = Info {
            path_index: Some(self.reward.index()),
            position: Some(self.world.telemetry().position()),
            ..Info::default()
        };
        Ok((observation, info))
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        check_action(self.action_space(), action)?;
        if self.over {
            return Err(EnvError::EpisodeOver);
        }
        let chosen = Action::new(action[0], action[1], action[2]);
        self.queue.push_back(self.controls.apply(chosen));
        // As in the live loop: the rest of the previous step under its action, then this
        // step's action (chosen `action_delay` steps ago) until the capture.
        let previous = self
            .queue
            .pop_front()
            .expect("the queue holds the applied action");
        let current = self.queue[0];
        self.world
            .advance(previous, self.timing.time_step - self.timing.obs_capture);
        self.world.advance(current, self.timing.obs_capture);
        let mut observation = self.observe(false)?;
        self.actions.push(&chosen.to_array());
        self.actions.append_to(&mut observation);
        let telemetry = self.world.telemetry();
        let position = telemetry.position();
        let reward = self.reward.step(position, telemetry.is_finished());
        self.steps += 1;
        let terminated = reward.end.is_some();
        let truncated = !terminated && self.steps >= self.ep_max_length;
        self.over = terminated || truncated;
        Ok(Step {
            observation,
            reward: reward.total,
            terminated,
            truncated,
            info: Info {
                end: reward.end,
                path_index: Some(reward.index),
                position: Some(position),
                lap_time: self.world.finish_time(),
                delays: Some(self.known_delays()),
            },
        })
    }
}
