//! Samples on the wire: a worker's transitions as [`proto::SampleBatch`]es, compressed, and
//! rebuilt in the trainer's replay memory.
//!
//! A batch holds segments: consecutive steps of one episode from the observation they start at
//! (sent whole). Every later observation carries its floats and only the frames of its image
//! stack that the previous observation does not have — the stack is the previous one's last
//! (depth − n) frames and these n, so a plain frame stack sends one frame a step, a repeated
//! observation (DelayedEnv) none — each frame a lossless grey PNG. Every batch starts a new
//! segment, so a batch dropped on the way costs only its own steps.

use std::io::Cursor;

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ExtendedColorType, ImageEncoder, ImageReader};

use super::RemoteError;
use super::proto;
use env::{Delays, ImageShape, Observation};
#[cfg(feature = "trainer")]
use learn::{ReplayMemory, Transition};
use policy::InputShape;

/// A live loop's figures as an episode summary carries them, and back.
impl From<learn::LoopFigures> for proto::LoopFigures {
    fn from(figures: learn::LoopFigures) -> Self {
        Self {
            mean_period_ms: figures.mean_period_ms,
            jitter_p99_ms: figures.jitter_p99_ms,
            observation_age_p50_ms: figures.observation_age_p50_ms,
            observation_age_p99_ms: figures.observation_age_p99_ms,
            timeouts: figures.timeouts,
        }
    }
}

impl From<proto::LoopFigures> for learn::LoopFigures {
    fn from(figures: proto::LoopFigures) -> Self {
        Self {
            mean_period_ms: figures.mean_period_ms,
            jitter_p99_ms: figures.jitter_p99_ms,
            observation_age_p50_ms: figures.observation_age_p50_ms,
            observation_age_p99_ms: figures.observation_age_p99_ms,
            timeouts: figures.timeouts,
        }
    }
}

/// One transition, owned: what a worker took and what the trainer rebuilds.
#[derive(Clone, Debug, PartialEq)]
pub struct OwnedStep {
    pub action: Vec<f32>,
    pub reward: f64,
    pub terminal: bool,
    pub end: bool,
    pub delays: Option<Delays>,
    pub next: Observation,
}

/// Consecutive steps of one episode from `first`.
#[derive(Clone, Debug, PartialEq)]
pub struct Run {
    pub first: Observation,
    pub steps: Vec<OwnedStep>,
}

impl Run {
    /// Pushes its transitions into `memory`.
    #[cfg(feature = "trainer")]
    pub fn push_into(&self, memory: &mut ReplayMemory) {
        let mut observation = &self.first;
        for step in &self.steps {
            memory.push(&Transition {
                observation,
                action: &step.action,
                reward: step.reward,
                next_observation: &step.next,
                terminal: step.terminal,
                end: step.end,
                delays: step.delays,
            });
            observation = &step.next;
        }
    }
}

/// Builds a worker's batches step by step.
pub struct SampleEncoder {
    worker: String,
    /// This encoder's random id, sent with each batch.
    session: u64,
    images: Option<ImageShape>,
    sequence: u64,
    segments: Vec<proto::Segment>,
    episodes: Vec<proto::EpisodeSummary>,
    /// The last observation of the open segment (what the next step's x is).
    previous: Option<Observation>,
    /// Steps in the open batch.
    steps: usize,
    /// What the batch must rebuild into, kept when verifying.
    originals: Option<Vec<Run>>,
}

impl SampleEncoder {
    /// `verify`: every batch is decoded again and compared with the transitions it came from
    /// (the debug check; costs a decode per batch).
    pub fn new(worker: &str, images: Option<ImageShape>, verify: bool) -> Self {
        Self {
            worker: worker.into(),
            session: rand::random(),
            images,
            sequence: 0,
            segments: Vec::new(),
            episodes: Vec::new(),
            previous: None,
            steps: 0,
            originals: verify.then(Vec::new),
        }
    }

    /// A new episode starts at `observation`.
    pub fn start(&mut self, observation: &Observation) -> Result<(), RemoteError> {
        self.segments.push(proto::Segment {
            first: Some(self.encode(observation, None)?),
            steps: Vec::new(),
        });
        if let Some(originals) = &mut self.originals {
            originals.push(Run {
                first: observation.clone(),
                steps: Vec::new(),
            });
        }
        self.previous = Some(observation.clone());
        Ok(())
    }

    /// The step from the current observation: `step.next` becomes the current one.
    pub fn push(&mut self, step: &OwnedStep) -> Result<(), RemoteError> {
        let Some(previous) = self.previous.take() else {
            return Err(RemoteError::Samples("push before start".into()));
        };
        if self.segments.is_empty() {
            // A batch was taken mid-episode: the new one starts from the current observation.
            self.segments.push(proto::Segment {
                first: Some(self.encode(&previous, None)?),
                steps: Vec::new(),
            });
            if let Some(originals) = &mut self.originals {
                originals.push(Run {
                    first: previous.clone(),
                    steps: Vec::new(),
                });
            }
        }
        let next = self.encode(&step.next, Some(&previous))?;
        let segment = self.segments.last_mut().expect("a segment is open");
        segment.steps.push(proto::Step {
            action: step.action.clone(),
            reward: step.reward,
            terminal: step.terminal,
            end: step.end,
            delays: step.delays.map(|d| proto::Delays {
                omega: d.omega as u32,
                alpha: d.alpha as u32,
                kappa: d.kappa as u32,
            }),
            next: Some(next),
        });
        if let Some(originals) = &mut self.originals {
            originals
                .last_mut()
                .expect("a run is open")
                .steps
                .push(step.clone());
        }
        self.previous = Some(step.next.clone());
        self.steps += 1;
        Ok(())
    }

    pub fn episode(&mut self, summary: proto::EpisodeSummary) {
        self.episodes.push(summary);
    }

    /// Steps in the open batch.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// The open batch, if it holds anything; the next one starts a new segment. With
    /// verification on, fails if the batch does not rebuild into its transitions.
    pub fn take_batch(
        &mut self,
        dropped_steps: u64,
        decoder: Option<&SampleDecoder>,
    ) -> Result<Option<proto::SampleBatch>, RemoteError> {
        if self.steps == 0 && self.episodes.is_empty() {
            return Ok(None);
        }
        self.sequence += 1;
        let batch = proto::SampleBatch {
            worker: self.worker.clone(),
            sequence: self.sequence,
            segments: std::mem::take(&mut self.segments)
                .into_iter()
                .filter(|segment| !segment.steps.is_empty())
                .collect(),
            episodes: std::mem::take(&mut self.episodes),
            dropped_steps,
            session: self.session,
        };
        self.steps = 0;
        if let (Some(originals), Some(decoder)) = (&mut self.originals, decoder) {
            let expected: Vec<Run> = std::mem::take(originals)
                .into_iter()
                .filter(|run| !run.steps.is_empty())
                .collect();
            if decoder.decode(&batch)? != expected {
                return Err(RemoteError::Samples(format!(
                    "batch {} of {} does not rebuild into the transitions it was made of",
                    batch.sequence, batch.worker
                )));
            }
        }
        Ok(Some(batch))
    }

    /// An observation's floats and its new frames (all of them without `previous`).
    fn encode(
        &self,
        observation: &Observation,
        previous: Option<&Observation>,
    ) -> Result<proto::Observation, RemoteError> {
        let frames = match (self.images, &observation.images) {
            (Some(shape), Some(stack)) => {
                let old = previous.and_then(|p| p.images.as_deref());
                let new = new_frames(shape, old, stack);
                frames_of(shape, stack)
                    .skip(shape.depth - new)
                    .map(|frame| png(shape.side, frame))
                    .collect::<Result<_, _>>()?
            }
            (None, None) => Vec::new(),
            _ => {
                return Err(RemoteError::Samples(
                    "the observation's images do not match the env's space".into(),
                ));
            }
        };
        Ok(proto::Observation {
            floats: observation.floats.clone(),
            frames,
        })
    }
}

fn frames_of(shape: ImageShape, stack: &[u8]) -> std::slice::Chunks<'_, u8> {
    stack.chunks(shape.side * shape.side)
}

/// The fewest new frames n such that `stack` is the last (depth − n) frames of `old` followed
/// by n others.
fn new_frames(shape: ImageShape, old: Option<&[u8]>, stack: &[u8]) -> usize {
    let Some(old) = old else {
        return shape.depth;
    };
    let frame = shape.side * shape.side;
    (0..shape.depth)
        .find(|&n| old[n * frame..] == stack[..(shape.depth - n) * frame])
        .unwrap_or(shape.depth)
}

fn png(side: usize, frame: &[u8]) -> Result<Vec<u8>, RemoteError> {
    let mut bytes = Vec::with_capacity(frame.len() / 2);
    PngEncoder::new_with_quality(&mut bytes, CompressionType::Fast, FilterType::Adaptive)
        .write_image(frame, side as u32, side as u32, ExtendedColorType::L8)
        .map_err(|e| RemoteError::Samples(format!("encoding a frame: {e}")))?;
    Ok(bytes)
}

/// Checks and rebuilds batches for observations of `input` and actions of `action_dim`.
#[derive(Clone, Debug)]
pub struct SampleDecoder {
    input: InputShape,
    action_dim: usize,
}

/// What one batch may hold: no worker sends more, and a hostile one must not make the trainer
/// allocate more (an image step without frames rebuilds a whole stack from a few bytes).
pub const MAX_BATCH_STEPS: usize = 100_000;
pub const MAX_DECODED_BYTES: usize = 1 << 30;
pub const MAX_WORKER_NAME: usize = 64;
/// Bounds of a step's values: far beyond what an env gives, short of what f32 cannot hold.
const MAX_REWARD: f64 = 1e6;
const MAX_FLOAT: f32 = 1e6;
const MAX_DELAY: u32 = 1_000;

impl SampleDecoder {
    pub fn new(input: InputShape, action_dim: usize) -> Self {
        Self { input, action_dim }
    }

    /// Every run of the batch, or the first thing wrong with it (nothing is half-decoded):
    /// its size is checked before anything is allocated, and every value against what an env
    /// can give.
    pub fn decode(&self, batch: &proto::SampleBatch) -> Result<Vec<Run>, RemoteError> {
        self.check_size(batch).map_err(RemoteError::Samples)?;
        batch
            .segments
            .iter()
            .enumerate()
            .map(|(k, segment)| {
                self.decode_segment(segment)
                    .map_err(|e| RemoteError::Samples(format!("segment {k}: {e}")))
            })
            .collect()
    }

    /// The batch's steps, decoded bytes, worker name and episode summaries within bounds.
    fn check_size(&self, batch: &proto::SampleBatch) -> Result<(), String> {
        if batch.worker.len() > MAX_WORKER_NAME {
            return Err(format!(
                "a worker name of {} bytes (at most {MAX_WORKER_NAME})",
                batch.worker.len()
            ));
        }
        let observations: usize = batch.segments.iter().map(|s| 1 + s.steps.len()).sum();
        let observation_bytes = 4 * self.input.floats + self.input.images.map_or(0, |i| i.len());
        if observations > MAX_BATCH_STEPS
            || observations.saturating_mul(observation_bytes) > MAX_DECODED_BYTES
        {
            return Err(format!(
                "{observations} observations of {observation_bytes} bytes (at most \
                 {MAX_BATCH_STEPS} and {MAX_DECODED_BYTES} bytes a batch)"
            ));
        }
        let ends = batch
            .segments
            .iter()
            .flat_map(|s| &s.steps)
            .filter(|step| step.end)
            .count();
        if batch.episodes.len() > ends {
            return Err(format!(
                "{} episode summaries for {ends} episode ends",
                batch.episodes.len()
            ));
        }
        let plausible = |e: &proto::EpisodeSummary| {
            e.episode_return.abs() <= MAX_REWARD * f64::from(e.length.max(1))
                && e.lap_time.is_none_or(|t| (0.0..1e6).contains(&t))
                && e.live_loop.as_ref().is_none_or(|l| {
                    [
                        l.mean_period_ms,
                        l.jitter_p99_ms,
                        l.observation_age_p50_ms,
                        l.observation_age_p99_ms,
                    ]
                    .iter()
                    .all(|ms| (0.0..1e9).contains(ms))
                })
        };
        if let Some(episode) = batch.episodes.iter().find(|e| !plausible(e)) {
            return Err(format!(
                "episode {}: return {} over {} steps, lap time {:?}, loop {:?}",
                episode.episode,
                episode.episode_return,
                episode.length,
                episode.lap_time,
                episode.live_loop
            ));
        }
        Ok(())
    }

    fn decode_segment(&self, segment: &proto::Segment) -> Result<Run, String> {
        let first = segment.first.as_ref().ok_or("no first observation")?;
        let first = self.decode_observation(first, None)?;
        let mut steps: Vec<OwnedStep> = Vec::with_capacity(segment.steps.len());
        for (k, step) in segment.steps.iter().enumerate() {
            let fail = |reason: String| format!("step {k}: {reason}");
            if step.action.len() != self.action_dim {
                return Err(fail(format!(
                    "{} action components, the trainer's env takes {}",
                    step.action.len(),
                    self.action_dim
                )));
            }
            // A reward that f32 turns into infinity, an action no policy makes: NaN losses.
            if !within(step.reward, MAX_REWARD) {
                return Err(fail(format!(
                    "reward {:?} is not a number within ±{MAX_REWARD:?}",
                    step.reward
                )));
            }
            if let Some(a) = step.action.iter().find(|&&a| !within(a.into(), 1.0)) {
                return Err(fail(format!("action component {a:?} lies outside [-1, 1]")));
            }
            if step.terminal && !step.end {
                return Err(fail("terminal, but not the end of its episode".into()));
            }
            if let Some(d) = step
                .delays
                .filter(|d| d.omega.max(d.alpha).max(d.kappa) > MAX_DELAY)
            {
                return Err(fail(format!(
                    "delays ω {}, α {}, κ {} beyond {MAX_DELAY} steps",
                    d.omega, d.alpha, d.kappa
                )));
            }
            let previous = steps.last().map_or(&first, |s| &s.next);
            let next = step.next.as_ref().ok_or_else(|| fail("no next".into()))?;
            let next = self
                .decode_observation(next, Some(previous))
                .map_err(fail)?;
            steps.push(OwnedStep {
                action: step.action.clone(),
                reward: step.reward,
                terminal: step.terminal,
                end: step.end,
                delays: step.delays.map(|d| Delays {
                    omega: d.omega as usize,
                    alpha: d.alpha as usize,
                    kappa: d.kappa as usize,
                }),
                next,
            });
        }
        Ok(Run { first, steps })
    }

    fn decode_observation(
        &self,
        observation: &proto::Observation,
        previous: Option<&Observation>,
    ) -> Result<Observation, String> {
        if observation.floats.len() != self.input.floats {
            return Err(format!(
                "{} observation floats, the trainer's env makes {}",
                observation.floats.len(),
                self.input.floats
            ));
        }
        if let Some(x) = observation
            .floats
            .iter()
            .find(|&&x| !within(x.into(), MAX_FLOAT.into()))
        {
            return Err(format!(
                "observation float {x:?} is not a number within ±{MAX_FLOAT:?}"
            ));
        }
        let images = match self.input.images {
            None if observation.frames.is_empty() => None,
            None => return Err("frames for an env without images".into()),
            Some(shape) => {
                let new = observation.frames.len();
                let kept = match previous.and_then(|p| p.images.as_deref()) {
                    Some(old) if new <= shape.depth => &old[new * shape.side * shape.side..],
                    _ if new == shape.depth => &[][..],
                    _ => {
                        return Err(format!(
                            "{new} frames where the stack of {} needs {}",
                            shape.depth,
                            if previous.is_some() {
                                format!("at most {}", shape.depth)
                            } else {
                                "all".into()
                            }
                        ));
                    }
                };
                let mut stack = Vec::with_capacity(shape.len());
                stack.extend_from_slice(kept);
                for bytes in &observation.frames {
                    stack.extend(decode_png(shape.side, bytes)?);
                }
                Some(stack)
            }
        };
        Ok(Observation {
            floats: observation.floats.clone(),
            images,
        })
    }
}

/// |value| ≤ bound, false for NaN.
fn within(value: f64, bound: f64) -> bool {
    value.abs() <= bound
}

/// A grey PNG of `side × side`, or why not; the size is checked before the pixels are read,
/// and what the decoder may allocate on the way (a compressed colour profile, which `png`
/// then drops) is bounded by a frame's worth, not the 512 MiB of `image`'s default.
fn decode_png(side: usize, bytes: &[u8]) -> Result<Vec<u8>, String> {
    let mut reader = ImageReader::with_format(Cursor::new(bytes), image::ImageFormat::Png);
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(side as u32);
    limits.max_image_height = Some(side as u32);
    limits.max_alloc = Some(4 * (side * side) as u64 + (64 << 10));
    reader.limits(limits);
    let decoder = reader.into_decoder().map_err(|e| format!("a frame: {e}"))?;
    let (width, height) = image::ImageDecoder::dimensions(&decoder);
    if (width as usize, height as usize) != (side, side) {
        return Err(format!(
            "a {width}×{height} frame, the stack's are {side}×{side}"
        ));
    }
    if image::ImageDecoder::color_type(&decoder) != image::ColorType::L8 {
        return Err("a frame that is not 8-bit grey".into());
    }
    let mut pixels = vec![0; side * side];
    image::ImageDecoder::read_image(decoder, &mut pixels).map_err(|e| format!("a frame: {e}"))?;
    Ok(pixels)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shape() -> ImageShape {
        ImageShape { depth: 4, side: 8 }
    }

    fn frame(value: u8) -> Vec<u8> {
        (0..64).map(|i| value.wrapping_add(i)).collect()
    }

    fn observation(frames: &[u8], speed: f32) -> Observation {
        Observation {
            floats: vec![speed, 1.0],
            images: Some(frames.iter().flat_map(|&v| frame(v)).collect()),
        }
    }

    fn step(next: Observation) -> OwnedStep {
        OwnedStep {
            action: vec![0.5, -0.5],
            reward: 1.5,
            terminal: false,
            end: false,
            delays: Some(Delays {
                omega: 1,
                alpha: 2,
                kappa: 0,
            }),
            next,
        }
    }

    #[test]
    fn a_frame_stack_sends_one_new_frame_a_step_and_rebuilds_exactly() {
        let decoder = SampleDecoder::new(
            InputShape {
                floats: 2,
                images: Some(shape()),
            },
            2,
        );
        let mut encoder = SampleEncoder::new("w", Some(shape()), true);
        encoder.start(&observation(&[1, 1, 1, 1], 0.0)).unwrap();
        // A shift by one, a repeat (a delayed env), a shift by two, a whole new stack.
        for frames in [[1, 1, 1, 2], [1, 1, 1, 2], [1, 2, 3, 4], [9, 8, 7, 6]] {
            encoder.push(&step(observation(&frames, 1.0))).unwrap();
        }
        let batch = encoder.take_batch(0, Some(&decoder)).unwrap().unwrap();
        let sent: Vec<usize> = batch.segments[0]
            .steps
            .iter()
            .map(|s| s.next.as_ref().unwrap().frames.len())
            .collect();
        assert_eq!(sent, [1, 0, 2, 4]);
        assert_eq!(batch.segments[0].first.as_ref().unwrap().frames.len(), 4);
        // The next batch starts from the current observation, whole.
        encoder
            .push(&step(observation(&[8, 7, 6, 5], 2.0)))
            .unwrap();
        let batch = encoder.take_batch(3, Some(&decoder)).unwrap().unwrap();
        assert_eq!(batch.sequence, 2);
        assert_eq!(batch.dropped_steps, 3);
        let runs = decoder.decode(&batch).unwrap();
        assert_eq!(runs[0].first, observation(&[9, 8, 7, 6], 1.0));
        assert_eq!(runs[0].steps[0].next, observation(&[8, 7, 6, 5], 2.0));
    }

    #[test]
    fn a_batch_that_does_not_fit_the_trainer_is_refused_whole() {
        let mut encoder = SampleEncoder::new("w", None, false);
        encoder
            .start(&Observation {
                floats: vec![0.0; 3],
                images: None,
            })
            .unwrap();
        encoder
            .push(&step(Observation {
                floats: vec![1.0; 3],
                images: None,
            }))
            .unwrap();
        let batch = encoder.take_batch(0, None).unwrap().unwrap();
        let wrong = SampleDecoder::new(InputShape::floats(4), 2);
        let error = wrong.decode(&batch).unwrap_err().to_string();
        assert!(
            error.contains("3 observation floats, the trainer's env makes 4"),
            "{error}"
        );
        let right = SampleDecoder::new(InputShape::floats(3), 2);
        assert_eq!(right.decode(&batch).unwrap()[0].steps.len(), 1);

        let mut bad = batch.clone();
        bad.segments[0].steps[0].reward = f64::NAN;
        assert!(right.decode(&bad).is_err());
        let images = SampleDecoder::new(
            InputShape {
                floats: 3,
                images: Some(shape()),
            },
            2,
        );
        let error = images.decode(&batch).unwrap_err().to_string();
        assert!(
            error.contains("0 frames where the stack of 4 needs all"),
            "{error}"
        );
        let mut garbage = batch;
        garbage.segments[0].first.as_mut().unwrap().frames = vec![vec![7; 40]; 4];
        assert!(images.decode(&garbage).is_err());
    }

    /// A batch of one 3-float step, as `w` sends it.
    fn one_step_batch() -> proto::SampleBatch {
        let mut encoder = SampleEncoder::new("w", None, false);
        let floats = |v: f32| Observation {
            floats: vec![v; 3],
            images: None,
        };
        encoder.start(&floats(0.0)).unwrap();
        encoder.push(&step(floats(1.0))).unwrap();
        encoder.take_batch(0, None).unwrap().unwrap()
    }

    #[test]
    fn values_no_env_gives_and_sizes_no_worker_sends_are_refused_before_decoding() {
        let decoder = SampleDecoder::new(InputShape::floats(3), 2);
        assert!(decoder.decode(&one_step_batch()).is_ok());
        type Spoil = fn(&mut proto::SampleBatch);
        let cases: [(Spoil, &str); 8] = [
            (
                |b| b.segments[0].steps[0].reward = 1e300,
                "reward 1e300 is not a number within",
            ),
            (
                |b| b.segments[0].steps[0].action[0] = 2.0,
                "action component 2.0 lies outside [-1, 1]",
            ),
            (
                |b| {
                    let step = &mut b.segments[0].steps[0];
                    (step.terminal, step.end) = (true, false);
                },
                "terminal, but not the end of its episode",
            ),
            (
                |b| {
                    b.segments[0].steps[0].delays = Some(proto::Delays {
                        omega: 5_000,
                        alpha: 1,
                        kappa: 0,
                    })
                },
                "beyond 1000 steps",
            ),
            (
                |b| b.segments[0].steps[0].next.as_mut().unwrap().floats[1] = 1e30,
                "is not a number within",
            ),
            (
                |b| b.worker = "w".repeat(31 << 20),
                "a worker name of 32505856 bytes",
            ),
            (
                |b| b.episodes = vec![proto::EpisodeSummary::default(); 10],
                "10 episode summaries for 0 episode ends",
            ),
            (
                |b| {
                    let step = b.segments[0].steps[0].clone();
                    b.segments[0].steps = vec![step; MAX_BATCH_STEPS];
                },
                "100001 observations",
            ),
        ];
        for (spoil, reason) in cases {
            let mut batch = one_step_batch();
            spoil(&mut batch);
            let error = decoder.decode(&batch).unwrap_err().to_string();
            assert!(error.contains(reason), "{reason}: {error}");
        }
        // Frame-less image steps: a few bytes each on the wire, a whole stack each decoded.
        let stacks = SampleDecoder::new(
            InputShape {
                floats: 3,
                images: Some(ImageShape {
                    depth: 4,
                    side: 256,
                }),
            },
            2,
        );
        let mut batch = one_step_batch();
        let step = batch.segments[0].steps[0].clone();
        batch.segments[0].steps = vec![step; 5_000];
        let error = stacks.decode(&batch).unwrap_err().to_string();
        assert!(
            error.contains("5001 observations of 262156 bytes"),
            "{error}"
        );
    }
}
