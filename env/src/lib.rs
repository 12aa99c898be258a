//! Environments: the turn-based [`Env`] trait and its implementations — the
//! synthetic world ([`SimEnv`]), the live real-time loop ([`RealTimeEnv`] over a
//! [`RealTimeInterface`] such as [`LiveRacing`]), random delays on any env ([`DelayedEnv`])
//! and the swing-up [`Pendulum`].

pub mod delayed;
mod factory;
pub mod live;
pub mod observation;
pub mod pendulum;
pub mod realtime;
mod recorded_drive;
pub mod scripted;
pub mod sim;

use std::fmt;

pub use delayed::{DelayConfig, DelayLaw, DelayedEnv};
pub use factory::{EnvKind, PENDULUM_STEPS, make_env};
pub use live::{LiveConfig, LiveProfile, LiveRacing, ObserveReport, ObserveTimings};
pub use observation::{ActionBuffer, Pipeline, follow_the_gap};
pub use pendulum::Pendulum;
pub use realtime::{
    Benchmarks, CaptureTiming, LoopReport, RealTimeConfig, RealTimeEnv, RealTimeInterface,
};
pub use recorded_drive::{DriveSummary, RecordError, record_autopilot};
pub use scripted::{ScriptedLog, ScriptedWorld};
pub use sim::{Controls, SimConfig, SimEnv};

/// Episode seeds lie below this: seeds from it up are free for evaluations.
pub const EPISODE_SEEDS: u64 = 1 << 40;

/// The seed of everything random in episode `episode` of a run seeded `seed` (its reset, its
/// exploration and the learner's draws): SplitMix64 of the pair, below [`EPISODE_SEEDS`], so
/// that runs, workers and episodes with different seeds draw apart.
pub fn episode_seed(seed: u64, episode: u64) -> u64 {
    let mut z = seed ^ episode.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    (z ^ (z >> 31)) & (EPISODE_SEEDS - 1)
}

/// What an environment gives the agent: a float vector (its layout named by the env's
/// [`ObservationSpace`]) and, for the image pipeline, a stack of grey images.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Observation {
    pub floats: Vec<f32>,
    /// `depth × side × side` grey bytes, oldest image first (divide by 256 for the network).
    pub images: Option<Vec<u8>>,
}

/// A named run of floats inside [`Observation::floats`].
#[derive(Clone, Debug, PartialEq)]
pub struct ObservationSegment {
    pub name: String,
    pub len: usize,
}

/// The shape of an image stack.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ImageShape {
    pub depth: usize,
    pub side: usize,
}

impl ImageShape {
    pub fn len(&self) -> usize {
        self.depth * self.side * self.side
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// What the observation holds, in order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ObservationSpace {
    pub segments: Vec<ObservationSegment>,
    pub images: Option<ImageShape>,
}

impl ObservationSpace {
    pub fn floats(segments: &[(&str, usize)]) -> Self {
        Self {
            segments: segments
                .iter()
                .map(|&(name, len)| ObservationSegment {
                    name: name.to_owned(),
                    len,
                })
                .collect(),
            images: None,
        }
    }

    pub fn with_images(mut self, shape: ImageShape) -> Self {
        self.images = Some(shape);
        self
    }

    /// The same space with `name` (`len` floats) appended.
    pub fn and(mut self, name: &str, len: usize) -> Self {
        self.segments.push(ObservationSegment {
            name: name.to_owned(),
            len,
        });
        self
    }

    /// Length of [`Observation::floats`].
    pub fn float_len(&self) -> usize {
        self.segments.iter().map(|s| s.len).sum()
    }

    /// Where segment `name` starts in the floats.
    pub fn offset_of(&self, name: &str) -> Option<usize> {
        let mut offset = 0;
        for segment in &self.segments {
            if segment.name == name {
                return Some(offset);
            }
            offset += segment.len;
        }
        None
    }

    /// Offset and length of the last segment called `name` (a delayed env's action buffer
    /// comes after the inner env's).
    pub fn last_segment(&self, name: &str) -> Option<(usize, usize)> {
        let mut offset = 0;
        let mut found = None;
        for segment in &self.segments {
            if segment.name == name {
                found = Some((offset, segment.len));
            }
            offset += segment.len;
        }
        found
    }
}

impl fmt::Display for ObservationSpace {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let parts: Vec<String> = self
            .segments
            .iter()
            .map(|s| format!("{} {}", s.name, s.len))
            .collect();
        write!(f, "{} floats ({})", self.float_len(), parts.join(", "))?;
        if let Some(shape) = self.images {
            write!(f, " + images {}×{}×{}", shape.depth, shape.side, shape.side)?;
        }
        Ok(())
    }
}

/// Actions are vectors in `[-1, 1]^dim` (racing: `[gas, brake, steer]`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ActionSpace {
    pub dim: usize,
}

/// Why an episode ended early, or what the delays were: what a step knows besides the reward.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Info {
    /// Why the episode ended (progress-reward rule or finish), when it did.
    pub end: Option<reward::EpisodeEnd>,
    /// Index of the furthest demonstration-path point reached (racing envs).
    pub path_index: Option<usize>,
    /// Where the car was when the observation was taken, world metres `[x, y, z]`.
    pub position: Option<[f64; 3]>,
    /// Lap time, seconds, when the car has finished.
    pub lap_time: Option<f64>,
    /// Delays of this observation (DelayedEnv, docs/architecture.md).
    pub delays: Option<Delays>,
}

/// ω: steps since the observation was produced; α: steps since the action that produced it was
/// sent; κ: how many steps old (at production) the action the world applies next was.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Delays {
    pub omega: usize,
    pub alpha: usize,
    pub kappa: usize,
}

/// One step's result.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Step {
    pub observation: Observation,
    pub reward: f64,
    /// The episode ended by the world's rules (finish, no progress, off track).
    pub terminated: bool,
    /// The episode was cut at its maximum length.
    pub truncated: bool,
    pub info: Info,
}

impl Step {
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// Everything an environment can fail with.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error(transparent)]
    Window(#[from] capture::WindowError),
    #[error(transparent)]
    Lidar(#[from] capture::lidar::LidarError),
    #[error(transparent)]
    Telemetry(#[from] reward::TelemetryError),
    #[error(transparent)]
    Control(#[from] control::ControlError),
    #[error(transparent)]
    Path(#[from] reward::PathError),
    #[error(transparent)]
    Track(#[from] tracks::TrackError),
    #[error("action has {got} components, the env takes {expected}")]
    ActionSize { expected: usize, got: usize },
    #[error("step called after the episode ended: call reset first")]
    EpisodeOver,
    #[error("{0}")]
    Setup(String),
    #[error("the real-time worker stopped: {0}")]
    Worker(String),
}

/// A turn-based environment.
pub trait Env {
    fn observation_space(&self) -> ObservationSpace;
    fn action_space(&self) -> ActionSpace;
    /// A new episode; `seed` makes its random draws (start pose, look) reproducible.
    fn reset(&mut self, seed: Option<u64>) -> Result<(Observation, Info), EnvError>;
    /// Applies `action` (in `[-1, 1]^dim`) for one time step.
    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError>;
    /// Pauses the world after the step in flight and lets go of its controls (a live game:
    /// every key up), before the caller does something slow; the next `step` returns that
    /// step's observation. A simulated world has nothing to let go of.
    fn pause(&mut self) -> Result<(), EnvError> {
        Ok(())
    }
    /// A real-time loop's timing so far (live games); a turn-based env keeps none.
    fn loop_report(&self) -> Option<LoopReport> {
        None
    }
}

/// An env chosen at run time (`rtrl train --env … --delayed`).
impl<E: Env + ?Sized> Env for Box<E> {
    fn observation_space(&self) -> ObservationSpace {
        (**self).observation_space()
    }
    fn action_space(&self) -> ActionSpace {
        (**self).action_space()
    }
    fn reset(&mut self, seed: Option<u64>) -> Result<(Observation, Info), EnvError> {
        (**self).reset(seed)
    }
    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        (**self).step(action)
    }
    fn pause(&mut self) -> Result<(), EnvError> {
        (**self).pause()
    }
    fn loop_report(&self) -> Option<LoopReport> {
        (**self).loop_report()
    }
}

/// Checks an action's length against the space.
pub(crate) fn check_action(space: ActionSpace, action: &[f32]) -> Result<(), EnvError> {
    if action.len() == space.dim {
        Ok(())
    } else {
        Err(EnvError::ActionSize {
            expected: space.dim,
            got: action.len(),
        })
    }
}
