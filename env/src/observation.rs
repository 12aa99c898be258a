//! Observation builders shared by the live loop and the synthetic env, and the
//! action buffer every racing observation ends with (§4).

use std::sync::atomic::{AtomicU64, Ordering};

use capture::{FrameStack, Lidar, LidarConfig, LidarHistory, Pixels, StackConfig};
use reward::Telemetry;
use serde::{Deserialize, Serialize};

use super::{EnvError, ImageShape, Observation, ObservationSpace};

/// Scales of the reference system: km/h, gear and rpm to about unit size.
const SPEED_SCALE: f32 = 1.0 / 1000.0;
/// An observation float at most this large: far beyond any scan or speed, short of what a
/// network's arithmetic turns into infinity.
const MAX_OBSERVATION_FLOAT: f32 = 1e6;

/// Observation floats that were not finite (a telemetry packet's NaN speed, say), replaced.
static NON_FINITE_INPUTS: AtomicU64 = AtomicU64::new(0);

/// How many observation floats this process replaced because they were NaN or infinite.
pub fn non_finite_inputs() -> u64 {
    NON_FINITE_INPUTS.load(Ordering::Relaxed)
}

/// NaN becomes 0 and ±infinity (or anything past ±[`MAX_OBSERVATION_FLOAT`]) the bound, so
/// that neither the replay memory nor the policy sees them; each one is counted, and warned of
/// (the first, then every 1,000th).
fn sanitise(floats: &mut [f32]) {
    for x in floats
        .iter_mut()
        .filter(|x| !x.is_finite() || x.abs() > MAX_OBSERVATION_FLOAT)
    {
        let replaced = if x.is_nan() {
            0.0
        } else {
            x.clamp(-MAX_OBSERVATION_FLOAT, MAX_OBSERVATION_FLOAT)
        };
        let count = NON_FINITE_INPUTS.fetch_add(1, Ordering::Relaxed) + 1;
        if count % 1000 == 1 {
            tracing::warn!(
                value = %x,
                replaced_with = replaced,
                count,
                "an observation float was not finite (telemetry or capture): replaced"
            );
        }
        *x = replaced;
    }
}
const GEAR_SCALE: f32 = 1.0 / 10.0;
const RPM_SCALE: f32 = 1.0 / 10_000.0;

/// Which observation the racing envs build.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Pipeline {
    /// Speed plus the last 4 lidar scans (19 beams each), for an MLP.
    #[default]
    Lidar,
    /// The last 4 grey 64×64 frames plus speed, gear and rpm, for a CNN.
    Images,
}

impl std::str::FromStr for Pipeline {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        match text {
            "lidar" => Ok(Self::Lidar),
            "images" => Ok(Self::Images),
            other => Err(format!("unknown pipeline `{other}`: use lidar or images")),
        }
    }
}

/// Turns one frame and the telemetry that goes with it into an observation (without the action
/// buffer). Reset fills the history with the first frame; each later frame replaces the oldest.
#[derive(Clone, Debug)]
pub enum ObservationBuilder {
    Lidar {
        lidar: Lidar,
        history: LidarHistory,
        scan: Vec<f32>,
        /// Beam lengths are given in frame heights, so frames of any size give the same values.
        per_pixel: f32,
    },
    Images {
        stack: FrameStack,
    },
}

impl ObservationBuilder {
    pub fn new(
        pipeline: Pipeline,
        lidar: &LidarConfig,
        images: &StackConfig,
        width: usize,
        height: usize,
    ) -> Result<Self, EnvError> {
        Ok(match pipeline {
            Pipeline::Lidar => {
                let lidar = Lidar::new(lidar.clone(), width, height)?;
                let beams = lidar.beam_count();
                Self::Lidar {
                    history: LidarHistory::new(beams, lidar.config().history.max(1)),
                    scan: vec![0.0; beams],
                    lidar,
                    per_pixel: 1.0 / height as f32,
                }
            }
            Pipeline::Images => Self::Images {
                stack: FrameStack::from_config(width, height, images),
            },
        })
    }

    /// The newest lidar scan in pixels, and its lidar (lidar pipeline): what `rtrl check`
    /// draws.
    pub fn newest_scan(&self) -> Option<(&Lidar, Vec<f32>)> {
        match self {
            Self::Lidar {
                lidar,
                scan,
                per_pixel,
                ..
            } => Some((lidar, scan.iter().map(|beam| beam / per_pixel).collect())),
            Self::Images { .. } => None,
        }
    }

    /// The frame stack (image pipeline).
    pub fn stack(&self) -> Option<&FrameStack> {
        match self {
            Self::Images { stack } => Some(stack),
            Self::Lidar { .. } => None,
        }
    }

    pub fn pipeline(&self) -> Pipeline {
        match self {
            Self::Lidar { .. } => Pipeline::Lidar,
            Self::Images { .. } => Pipeline::Images,
        }
    }

    /// The layout of what [`ObservationBuilder::observe`] returns.
    pub fn space(&self) -> ObservationSpace {
        match self {
            Self::Lidar { history, .. } => {
                ObservationSpace::floats(&[("speed", 1), ("lidar", history.len())])
            }
            Self::Images { stack } => {
                ObservationSpace::floats(&[("speed", 1), ("gear", 1), ("rpm", 1)]).with_images(
                    ImageShape {
                        depth: stack.depth(),
                        side: stack.side(),
                    },
                )
            }
        }
    }

    /// The first observation of an episode: the whole history is this frame.
    pub fn reset(
        &mut self,
        pixels: &impl Pixels,
        telemetry: &Telemetry,
    ) -> Result<Observation, EnvError> {
        self.build(pixels, telemetry, true)
    }

    /// The next observation: this frame replaces the oldest in the history.
    pub fn observe(
        &mut self,
        pixels: &impl Pixels,
        telemetry: &Telemetry,
    ) -> Result<Observation, EnvError> {
        self.build(pixels, telemetry, false)
    }

    fn build(
        &mut self,
        pixels: &impl Pixels,
        telemetry: &Telemetry,
        first: bool,
    ) -> Result<Observation, EnvError> {
        let speed = telemetry.speed * SPEED_SCALE;
        match self {
            Self::Lidar {
                lidar,
                history,
                scan,
                per_pixel,
            } => {
                lidar.scan(pixels, scan)?;
                for beam in scan.iter_mut() {
                    *beam *= *per_pixel;
                }
                if first {
                    history.reset(scan);
                } else {
                    history.push(scan);
                }
                let mut floats = vec![0.0; 1 + history.len()];
                floats[0] = speed;
                history.write_to(&mut floats[1..]);
                sanitise(&mut floats);
                Ok(Observation {
                    floats,
                    images: None,
                })
            }
            Self::Images { stack } => {
                if first {
                    stack.reset(pixels);
                } else {
                    stack.push(pixels);
                }
                let mut floats = vec![
                    speed,
                    telemetry.gear * GEAR_SCALE,
                    telemetry.rpm * RPM_SCALE,
                ];
                sanitise(&mut floats);
                Ok(Observation {
                    floats,
                    images: Some(stack.images().flatten().copied().collect()),
                })
            }
        }
    }
}

/// A scripted driver for the lidar observation (speed, then the scans oldest first): steer
/// toward the longest beam of the newest scan, gas below `max_speed` km/h while the road ahead
/// is open. Drives the built-in tracks slowly; for tests, benchmarks and sanity checks.
pub fn follow_the_gap(floats: &[f32], beams: usize, history: usize, max_speed: f32) -> [f32; 3] {
    let speed = floats[0] / SPEED_SCALE;
    let newest = &floats[1 + (history - 1) * beams..1 + history * beams];
    let longest = newest
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map_or(beams / 2, |(k, _)| k);
    // Beam 0 points right (90°), the middle one straight ahead, the last left (270°).
    let centre = (beams - 1) as f32 / 2.0;
    let steer = ((centre - longest as f32) / (centre / 3.0).max(1.0)).clamp(-1.0, 1.0);
    let ahead = newest[beams / 2];
    let gas = if speed < max_speed && ahead > 0.25 {
        1.0
    } else {
        0.0
    };
    [gas, 0.0, steer]
}

/// The last `len` actions, oldest first, appended to every observation.
#[derive(Clone, Debug, PartialEq)]
pub struct ActionBuffer {
    len: usize,
    dim: usize,
    /// `len × dim` floats, oldest action first.
    actions: Vec<f32>,
}

impl ActionBuffer {
    pub fn new(len: usize, dim: usize) -> Self {
        Self {
            len,
            dim,
            actions: vec![0.0; len * dim],
        }
    }

    /// Every slot becomes `default` (an episode's start).
    pub fn reset(&mut self, default: &[f32]) {
        for slot in self.actions.chunks_exact_mut(self.dim) {
            slot.copy_from_slice(default);
        }
    }

    /// `action` becomes the newest; the oldest falls out.
    pub fn push(&mut self, action: &[f32]) {
        if self.len == 0 {
            return;
        }
        self.actions.copy_within(self.dim.., 0);
        let newest = self.actions.len() - self.dim;
        self.actions[newest..].copy_from_slice(action);
    }

    /// How many actions it holds.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The `i`-th newest action (0: the newest).
    pub fn newest(&self, i: usize) -> &[f32] {
        let at = (self.len - 1 - i) * self.dim;
        &self.actions[at..at + self.dim]
    }

    /// Appends the buffer to an observation.
    pub fn append_to(&self, observation: &mut Observation) {
        observation.floats.extend_from_slice(&self.actions);
    }

    /// The space with the buffer appended.
    pub fn extend_space(&self, space: ObservationSpace) -> ObservationSpace {
        if self.len == 0 {
            space
        } else {
            space.and("actions", self.len * self.dim)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_buffer_keeps_the_last_actions_oldest_first() {
        let mut buffer = ActionBuffer::new(2, 3);
        buffer.reset(&[0.0, 0.0, 0.0]);
        buffer.push(&[1.0, 0.0, 0.0]);
        buffer.push(&[2.0, 0.0, 0.5]);
        buffer.push(&[3.0, 0.0, -0.5]);
        let mut observation = Observation::default();
        buffer.append_to(&mut observation);
        assert_eq!(observation.floats, vec![2.0, 0.0, 0.5, 3.0, 0.0, -0.5]);
        assert_eq!(buffer.newest(0), &[3.0, 0.0, -0.5]);
        buffer.reset(&[0.5, 0.5, 0.5]);
        assert_eq!(buffer.newest(1), &[0.5, 0.5, 0.5]);
    }

    #[test]
    fn follow_the_gap_steers_toward_the_longest_beam() {
        let mut floats = vec![0.05; 1 + 2 * 5];
        floats[1 + 5] = 0.9; // newest scan, beam 0: right
        let [gas, _, steer] = follow_the_gap(&floats, 5, 2, 60.0);
        assert_eq!(steer, 1.0);
        assert_eq!(gas, 0.0, "the road ahead is short");
        floats[1 + 5 + 2] = 1.0; // straight ahead is longest
        assert_eq!(follow_the_gap(&floats, 5, 2, 60.0), [1.0, 0.0, 0.0]);
    }

    #[test]
    fn a_nan_or_infinite_speed_reaches_no_observation_and_is_counted() {
        let (width, height) = (64, 32);
        let rgba = vec![128u8; 4 * width * height];
        let pixels = capture::RgbaPixels::new(&rgba, width, height);
        for pipeline in [Pipeline::Lidar, Pipeline::Images] {
            let mut builder = ObservationBuilder::new(
                pipeline,
                &LidarConfig::default(),
                &StackConfig::default(),
                width,
                height,
            )
            .unwrap();
            for (speed, expected) in [
                (f32::NAN, 0.0),
                (f32::INFINITY, MAX_OBSERVATION_FLOAT),
                (f32::NEG_INFINITY, -MAX_OBSERVATION_FLOAT),
            ] {
                let before = non_finite_inputs();
                let telemetry = Telemetry {
                    speed,
                    ..Telemetry::default()
                };
                let observation = builder.observe(&pixels, &telemetry).unwrap();
                assert!(
                    observation.floats.iter().all(|x| x.is_finite()),
                    "{pipeline:?}"
                );
                assert_eq!(observation.floats[0], expected, "{pipeline:?} {speed}");
                assert!(non_finite_inputs() > before);
            }
        }
    }

    #[test]
    fn an_empty_buffer_adds_nothing() {
        let mut buffer = ActionBuffer::new(0, 3);
        buffer.push(&[1.0, 1.0, 1.0]);
        let space = buffer.extend_space(ObservationSpace::floats(&[("speed", 1)]));
        assert_eq!(space.float_len(), 1);
    }
}
