//! Replay memory of steps (x, a, r, x′, terminal, end, delays of x′) in flat ring arrays, with
//! uniform sampling of single transitions (SAC) or of windows of K consecutive steps (DCAC,
//! RTAC with K = 1). A terminal step ends its episode without bootstrap; a truncated one keeps
//! its real x′; `end` marks both, and every break of a trajectory (a step whose x is not the
//! previous step's x′: interleaved workers, a lost batch, a resumed run), so that windows
//! know where the steps stop continuing one another. Image stacks are kept
//! as their frames, each frame once ([`FrameStore`]), and rebuilt when sampled.

use crate::checkpoint::StateError;
use std::collections::HashMap;

use rand::{Rng, RngExt};
use tch::{Device, Kind, Tensor};

use super::model::ObservationBatch;
use env::{Delays, ImageShape, Observation};
use policy::InputShape;

/// One step as the training loop stores it.
#[derive(Clone, Copy, Debug)]
pub struct Transition<'a> {
    pub observation: &'a Observation,
    pub action: &'a [f32],
    pub reward: f64,
    pub next_observation: &'a Observation,
    /// The episode ended by the world's rules: no bootstrap from x′.
    pub terminal: bool,
    /// The episode ended here, terminal or truncated.
    pub end: bool,
    /// ω and α of x′ (delayed envs).
    pub delays: Option<Delays>,
}

/// A batch on the learner's device: `[batch, …]` observations, `[batch, act]` actions, `[batch]`
/// rewards and terminals (1 where the episode ended by the world's rules).
#[derive(Debug)]
pub struct Batch {
    pub observations: ObservationBatch,
    pub actions: Tensor,
    pub rewards: Tensor,
    pub next_observations: ObservationBatch,
    pub terminals: Tensor,
}

/// Windows of K consecutive steps t … t+K−1: x₀ = x_t and, for i = 1 … K, xᵢ = x′ of step
/// t+i−1 with its transition's reward, flags and delays.
#[derive(Debug)]
pub struct Windows {
    /// x₀, `[B, …]`.
    pub first: ObservationBatch,
    /// x₁ … x_K, `[B, K, …]`.
    pub next: ObservationBatch,
    /// a₀ … a_{K−1}, `[B, K, act]`.
    pub actions: Tensor,
    /// r₀ … r_{K−1}, `[B, K]`.
    pub rewards: Tensor,
    /// 1 where the transition into xᵢ was terminal, `[B, K]`.
    pub terminals: Tensor,
    /// 1 where the transition into xᵢ ended the episode or the next stored step does not
    /// continue from xᵢ, `[B, K]` int64.
    pub ends: Tensor,
    /// ωᵢ and αᵢ of x₁ … x_K, `[B, K]` int64.
    pub omega: Tensor,
    pub alpha: Tensor,
}

/// Image stacks as their frames, each stored once: a ring of frames named by a running id
/// (frame f lives in slot f mod capacity) and, per memory slot, the ids of x's and x′'s
/// stacks. Consecutive stacks share all but their newest frame, so a step costs one frame
/// instead of two stacks (8 frames with the default depth 4).
#[derive(Clone, Debug)]
struct FrameStore {
    shape: ImageShape,
    /// Frames it holds at most.
    capacity: usize,
    /// Grows to `capacity · side²` bytes.
    frames: Vec<u8>,
    /// Ids ever given out; the next frame gets this one.
    stored: u64,
    /// The oldest id still held.
    oldest: u64,
    observation_ids: Vec<u64>,
    next_ids: Vec<u64>,
}

impl FrameStore {
    /// For `steps` memory slots: room for one frame a step, the first frame of an episode
    /// of 4 steps or more, and two whole stacks.
    fn new(shape: ImageShape, steps: usize) -> Self {
        Self {
            shape,
            capacity: steps + steps / 4 + 2 * shape.depth,
            frames: Vec::new(),
            stored: 0,
            oldest: 0,
            observation_ids: vec![0; steps * shape.depth],
            next_ids: vec![0; steps * shape.depth],
        }
    }

    fn frame_len(&self) -> usize {
        self.shape.side * self.shape.side
    }

    fn holds(&self, id: u64) -> bool {
        (self.oldest..self.stored).contains(&id)
    }

    fn frame(&self, id: u64) -> &[u8] {
        let at = (id % self.capacity as u64) as usize * self.frame_len();
        &self.frames[at..at + self.frame_len()]
    }

    fn add(&mut self, frame: &[u8]) -> u64 {
        let id = self.stored;
        let at = (id % self.capacity as u64) as usize * self.frame_len();
        if at == self.frames.len() {
            self.frames.extend_from_slice(frame);
        } else {
            self.frames[at..at + frame.len()].copy_from_slice(frame);
        }
        self.stored += 1;
        self.oldest = self
            .oldest
            .max(self.stored.saturating_sub(self.capacity as u64));
        id
    }

    /// The ids of `stack`'s frames in `ids`: a frame equal to a held one of `known` or to an
    /// earlier frame of the stack keeps that id; the others are stored.
    fn store_stack(&mut self, stack: &[u8], known: &[u64], ids: &mut [u64]) {
        let frame_len = self.frame_len();
        assert_eq!(
            stack.len(),
            self.shape.len(),
            "an image stack of {:?}",
            self.shape
        );
        for (j, frame) in stack.chunks_exact(frame_len).enumerate() {
            let same = known
                .iter()
                .chain(&ids[..j])
                .copied()
                .find(|&id| self.holds(id) && self.frame(id) == frame);
            ids[j] = same.unwrap_or_else(|| self.add(frame));
        }
    }

    /// Stores the stacks of x and x′ for `slot`, sharing frames with `previous` (the slot of
    /// the step before, whose x′ is usually this step's x).
    fn push(&mut self, slot: usize, previous: Option<usize>, observation: &[u8], next: &[u8]) {
        let depth = self.shape.depth;
        let known: Vec<u64> = previous
            .map(|p| self.next_ids[p * depth..(p + 1) * depth].to_vec())
            .unwrap_or_default();
        let mut observation_ids = vec![0; depth];
        self.store_stack(observation, &known, &mut observation_ids);
        let mut next_ids = vec![0; depth];
        self.store_stack(next, &observation_ids, &mut next_ids);
        self.observation_ids[slot * depth..(slot + 1) * depth].copy_from_slice(&observation_ids);
        self.next_ids[slot * depth..(slot + 1) * depth].copy_from_slice(&next_ids);
    }

    /// Whether x′ of `slot` is the image stack `stack`.
    fn next_stack_is(&self, slot: usize, stack: &[u8]) -> bool {
        let depth = self.shape.depth;
        self.next_ids[slot * depth..(slot + 1) * depth]
            .iter()
            .zip(stack.chunks_exact(self.frame_len()))
            .all(|(&id, frame)| self.holds(id) && self.frame(id) == frame)
    }

    /// Whether every frame slot `slot` names is still held.
    fn complete(&self, slot: usize) -> bool {
        let depth = self.shape.depth;
        let range = slot * depth..(slot + 1) * depth;
        self.observation_ids[range.clone()]
            .iter()
            .chain(&self.next_ids[range])
            .all(|&id| self.holds(id))
    }

    /// The stacks of x (or x′ when `next`) at `slots`, as `[slots, depth, side, side]` bytes.
    fn gather(&self, slots: &[usize], next: bool, device: Device) -> Tensor {
        let ids = if next {
            &self.next_ids
        } else {
            &self.observation_ids
        };
        let depth = self.shape.depth;
        let mut out = Vec::with_capacity(slots.len() * self.shape.len());
        for &slot in slots {
            for &id in &ids[slot * depth..(slot + 1) * depth] {
                out.extend_from_slice(self.frame(id));
            }
        }
        let side = self.shape.side as i64;
        Tensor::from_slice(&out)
            .view([slots.len() as i64, depth as i64, side, side])
            .to_device(device)
    }

    fn memory_bytes(&self) -> usize {
        self.frames.len() + 8 * (self.observation_ids.len() + self.next_ids.len())
    }

    /// The held frames in id order, the id range, and the ids of the steps at `slots`.
    fn state(&self, slots: &[usize]) -> Vec<(String, Tensor)> {
        let depth = self.shape.depth;
        let side = self.shape.side as i64;
        let held: Vec<u8> = (self.oldest..self.stored)
            .flat_map(|id| self.frame(id).iter().copied())
            .collect();
        let ids = |source: &[u64]| {
            let rows: Vec<i64> = slots
                .iter()
                .flat_map(|&slot| source[slot * depth..(slot + 1) * depth].iter())
                .map(|&id| id as i64)
                .collect();
            Tensor::from_slice(&rows).view([slots.len() as i64, depth as i64])
        };
        vec![
            (
                "frames".into(),
                Tensor::from_slice(&held).view([(self.stored - self.oldest) as i64, side, side]),
            ),
            (
                "frame_ids".into(),
                Tensor::from_slice(&[self.oldest as i64, self.stored as i64]),
            ),
            ("observation_frames".into(), ids(&self.observation_ids)),
            ("next_frames".into(), ids(&self.next_ids)),
        ]
    }

    /// Restores [`FrameStore::state`], the steps' ids into slots 0 … len−1.
    fn load_state(
        &mut self,
        saved: &HashMap<String, Tensor>,
        len: usize,
    ) -> Result<(), StateError> {
        let get = |name: &str| saved.get(name).ok_or(format!("`{name}` is missing"));
        let range = get("frame_ids")?;
        let (oldest, stored) = (
            range.int64_value(&[0]) as u64,
            range.int64_value(&[1]) as u64,
        );
        let frames = get("frames")?;
        let (held, side) = ((stored - oldest) as i64, self.shape.side as i64);
        if held > self.capacity as i64 || frames.size() != [held, side, side] {
            return Err(StateError(format!(
                "`frames` has shape {:?}, this memory holds at most {} frames of {side}×{side}",
                frames.size(),
                self.capacity
            )));
        }
        let bytes = Vec::<u8>::try_from(frames.flatten(0, -1)).map_err(|e| e.to_string())?;
        self.frames = vec![0; self.frame_len() * (stored.min(self.capacity as u64) as usize)];
        (self.oldest, self.stored) = (oldest, oldest);
        for frame in bytes.chunks_exact(self.frame_len()) {
            self.add(frame);
        }
        self.oldest = oldest;
        let depth = self.shape.depth;
        for (name, target) in [
            ("observation_frames", &mut self.observation_ids),
            ("next_frames", &mut self.next_ids),
        ] {
            let rows = get(name)?;
            if rows.size() != [len as i64, depth as i64] {
                return Err(StateError(format!(
                    "`{name}` has shape {:?}, expected [{len}, {depth}]",
                    rows.size()
                )));
            }
            let ids = Vec::<i64>::try_from(rows.flatten(0, -1)).map_err(|e| e.to_string())?;
            for (slot, id) in target.iter_mut().zip(ids) {
                *slot = id as u64;
            }
        }
        Ok(())
    }
}

fn image_stack(observation: &Observation) -> &[u8] {
    observation
        .images
        .as_deref()
        .expect("this memory stores image stacks: the observation has none")
}

/// A ring buffer of the newest `capacity` steps, in flat arrays.
#[derive(Clone, Debug)]
pub struct ReplayMemory {
    capacity: usize,
    observation_dim: usize,
    action_dim: usize,
    observations: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    next_observations: Vec<f32>,
    terminals: Vec<f32>,
    ends: Vec<f32>,
    omega: Vec<f32>,
    alpha: Vec<f32>,
    frames: Option<FrameStore>,
    len: usize,
    /// Slot the next step goes to.
    next: usize,
}

impl ReplayMemory {
    pub fn new(capacity: usize, input: InputShape, action_dim: usize) -> Self {
        assert!(
            capacity > 0,
            "a replay memory holds at least one transition"
        );
        let observation_dim = input.floats;
        Self {
            capacity,
            observation_dim,
            action_dim,
            observations: vec![0.0; capacity * observation_dim],
            actions: vec![0.0; capacity * action_dim],
            rewards: vec![0.0; capacity],
            next_observations: vec![0.0; capacity * observation_dim],
            terminals: vec![0.0; capacity],
            ends: vec![0.0; capacity],
            omega: vec![0.0; capacity],
            alpha: vec![0.0; capacity],
            frames: input.images.map(|shape| FrameStore::new(shape, capacity)),
            len: 0,
            next: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The float arrays, named, with their widths (floats per step).
    fn arrays(&self) -> [(&'static str, usize, &Vec<f32>); 8] {
        let (o, a) = (self.observation_dim, self.action_dim);
        [
            ("observations", o, &self.observations),
            ("actions", a, &self.actions),
            ("rewards", 1, &self.rewards),
            ("next_observations", o, &self.next_observations),
            ("terminals", 1, &self.terminals),
            ("ends", 1, &self.ends),
            ("omega", 1, &self.omega),
            ("alpha", 1, &self.alpha),
        ]
    }

    fn arrays_mut(&mut self) -> [(&'static str, usize, &mut Vec<f32>); 8] {
        let (o, a) = (self.observation_dim, self.action_dim);
        [
            ("observations", o, &mut self.observations),
            ("actions", a, &mut self.actions),
            ("rewards", 1, &mut self.rewards),
            ("next_observations", o, &mut self.next_observations),
            ("terminals", 1, &mut self.terminals),
            ("ends", 1, &mut self.ends),
            ("omega", 1, &mut self.omega),
            ("alpha", 1, &mut self.alpha),
        ]
    }

    /// Bytes its arrays and frames take.
    pub fn memory_bytes(&self) -> usize {
        let floats: usize = self.arrays().iter().map(|(_, _, array)| array.len()).sum();
        std::mem::size_of::<f32>() * floats
            + self.frames.as_ref().map_or(0, FrameStore::memory_bytes)
    }

    /// Image frames held (each stored once), if it stores images.
    pub fn frames_held(&self) -> Option<u64> {
        self.frames.as_ref().map(|f| f.stored - f.oldest)
    }

    /// Stores a step, replacing the oldest when full (and, with images, the oldest steps whose
    /// frames the frame ring no longer holds).
    pub fn push(&mut self, step: &Transition<'_>) {
        let (o, a, k) = (self.observation_dim, self.action_dim, self.next);
        let newest = (self.len > 0).then(|| (k + self.capacity - 1) % self.capacity);
        if let Some(previous) = newest
            && !self.continues(previous, step.observation)
        {
            // Another worker's batch, a batch lost on the way, a resumed run's new episode: the
            // previous step's trajectory stops there, and no window may run on past it.
            self.ends[previous] = 1.0;
        }
        if self.len == self.capacity {
            self.len -= 1;
        }
        if let Some(frames) = &mut self.frames {
            frames.push(
                k,
                newest,
                image_stack(step.observation),
                image_stack(step.next_observation),
            );
            while self.len > 0 && !frames.complete((k + self.capacity - self.len) % self.capacity) {
                self.len -= 1;
            }
        }
        let flag = |on: bool| if on { 1.0 } else { 0.0 };
        let delays = step.delays.unwrap_or_default();
        self.observations[k * o..(k + 1) * o].copy_from_slice(&step.observation.floats);
        self.actions[k * a..(k + 1) * a].copy_from_slice(step.action);
        self.rewards[k] = step.reward as f32;
        self.next_observations[k * o..(k + 1) * o].copy_from_slice(&step.next_observation.floats);
        self.terminals[k] = flag(step.terminal);
        self.ends[k] = flag(step.end);
        self.omega[k] = delays.omega as f32;
        self.alpha[k] = delays.alpha as f32;
        self.next = (k + 1) % self.capacity;
        self.len += 1;
    }

    /// Whether a step from `observation` continues the step at `slot`: its x is that step's x′.
    fn continues(&self, slot: usize, observation: &Observation) -> bool {
        let o = self.observation_dim;
        self.next_observations[slot * o..(slot + 1) * o] == observation.floats[..]
            && self
                .frames
                .as_ref()
                .is_none_or(|frames| frames.next_stack_is(slot, image_stack(observation)))
    }

    /// The slot of the step `age` places after the oldest one.
    fn slot(&self, age: usize) -> usize {
        (self.next + self.capacity - self.len + age) % self.capacity
    }

    /// Rows of `width` floats at `slots`, as a `[rows, width]` tensor on `device`.
    fn gather(source: &[f32], width: usize, slots: &[usize], device: Device) -> Tensor {
        let mut out = Vec::with_capacity(slots.len() * width);
        for &k in slots {
            out.extend_from_slice(&source[k * width..(k + 1) * width]);
        }
        Tensor::from_slice(&out)
            .view([slots.len() as i64, width as i64])
            .to_device(device)
    }

    /// x (or x′ when `next`) of the steps at `slots`: floats and image stacks.
    fn observations_at(&self, slots: &[usize], next: bool, device: Device) -> ObservationBatch {
        let floats = if next {
            &self.next_observations
        } else {
            &self.observations
        };
        ObservationBatch {
            floats: Self::gather(floats, self.observation_dim, slots, device),
            images: self
                .frames
                .as_ref()
                .map(|frames| frames.gather(slots, next, device)),
        }
    }

    /// `size` transitions drawn uniformly (with replacement).
    pub fn sample(&self, size: usize, rng: &mut impl Rng, device: Device) -> Batch {
        assert!(!self.is_empty(), "sampling an empty replay memory");
        let slots: Vec<usize> = (0..size)
            .map(|_| self.slot(rng.random_range(0..self.len)))
            .collect();
        let rows = |source: &[f32], width| Self::gather(source, width, &slots, device);
        Batch {
            observations: self.observations_at(&slots, false, device),
            actions: rows(&self.actions, self.action_dim),
            rewards: rows(&self.rewards, 1).squeeze_dim(1),
            next_observations: self.observations_at(&slots, true, device),
            terminals: rows(&self.terminals, 1).squeeze_dim(1),
        }
    }

    /// `size` windows of `k` consecutive steps, their starts drawn uniformly among the
    /// `len − k + 1` that have k steps after them (a window may run past an episode's end:
    /// `ends` says where, and DCAC's valid length stops there).
    pub fn sample_windows(
        &self,
        size: usize,
        k: usize,
        rng: &mut impl Rng,
        device: Device,
    ) -> Windows {
        assert!(
            k >= 1 && self.len >= k,
            "sampling windows of {k} from {} steps",
            self.len
        );
        let starts: Vec<usize> = (0..size)
            .map(|_| rng.random_range(0..=self.len - k))
            .collect();
        let first: Vec<usize> = starts.iter().map(|&t| self.slot(t)).collect();
        let steps: Vec<usize> = starts
            .iter()
            .flat_map(|&t| (0..k).map(move |i| t + i))
            .map(|age| self.slot(age))
            .collect();
        let (b, k) = (size as i64, k as i64);
        // `[B, K, …]`: the leading dimension of rows gathered for every step split in two.
        let per_step = |t: Tensor| {
            let size = t.size();
            t.view([&[b, k], &size[1..]].concat().as_slice())
        };
        let scalars =
            |source: &[f32]| per_step(Self::gather(source, 1, &steps, device)).squeeze_dim(2);
        let as_int = |t: Tensor| t.to_kind(Kind::Int64);
        let next = self.observations_at(&steps, true, device);
        Windows {
            first: self.observations_at(&first, false, device),
            next: ObservationBatch {
                floats: per_step(next.floats),
                images: next.images.map(per_step),
            },
            actions: per_step(Self::gather(&self.actions, self.action_dim, &steps, device)),
            rewards: scalars(&self.rewards),
            terminals: scalars(&self.terminals),
            ends: as_int(scalars(&self.ends)),
            omega: as_int(scalars(&self.omega)),
            alpha: as_int(scalars(&self.alpha)),
        }
    }

    /// Every step oldest first, the frames they name and the fill level: what a checkpoint
    /// saves so that a resumed run samples exactly what the original would have.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let slots: Vec<usize> = (0..self.len).map(|age| self.slot(age)).collect();
        let mut state: Vec<(String, Tensor)> = self
            .arrays()
            .iter()
            .map(|&(name, width, source)| {
                let rows = Self::gather(source, width, &slots, Device::Cpu);
                (name.to_string(), rows)
            })
            .collect();
        state.push(("fill".into(), Tensor::from_slice(&[self.len as i64])));
        if let Some(frames) = &self.frames {
            state.extend(frames.state(&slots));
        }
        state
    }

    /// Restores [`ReplayMemory::state`] (the steps into slots 0 … len−1); says what does not
    /// fit otherwise.
    pub fn load_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), StateError> {
        let fill = saved.get("fill").ok_or("`fill` is missing")?;
        let len = fill.int64_value(&[0]) as usize;
        if len > self.capacity {
            return Err(StateError(format!(
                "it holds {len} transitions, more than this run's memory_size {}",
                self.capacity
            )));
        }
        for (name, width, target) in self.arrays_mut() {
            let rows = saved.get(name).ok_or(format!("`{name}` is missing"))?;
            if rows.size() != [len as i64, width as i64] {
                return Err(StateError(format!(
                    "`{name}` has shape {:?}, expected [{len}, {width}]",
                    rows.size()
                )));
            }
            let values = Vec::<f32>::try_from(rows.flatten(0, -1)).map_err(|e| e.to_string())?;
            target[..len * width].copy_from_slice(&values);
        }
        match &mut self.frames {
            Some(frames) => frames.load_state(saved, len)?,
            None if saved.contains_key("frames") => {
                return Err(StateError(
                    "it stores image stacks, and this run's observations have none".into(),
                ));
            }
            None => {}
        }
        self.len = len;
        self.next = len % self.capacity;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;

    fn floats(floats: &[f32]) -> Observation {
        Observation {
            floats: floats.to_vec(),
            images: None,
        }
    }

    /// Step k: x = (k, k), a = −k, r = k, x′ = (k+1, k+1); ω = k mod 3, α = 1.
    fn filled(capacity: usize, steps: usize, end_at: &[usize]) -> ReplayMemory {
        let mut memory = ReplayMemory::new(capacity, InputShape::floats(2), 1);
        for k in 0..steps {
            let x = k as f32;
            memory.push(&Transition {
                observation: &floats(&[x, x]),
                action: &[-x],
                reward: f64::from(x),
                next_observation: &floats(&[x + 1.0, x + 1.0]),
                terminal: end_at.contains(&k),
                end: end_at.contains(&k),
                delays: Some(Delays {
                    omega: k % 3,
                    alpha: 1,
                    kappa: 0,
                }),
            });
        }
        memory
    }

    #[test]
    fn keeps_the_newest_transitions_and_samples_whole_ones() {
        let memory = filled(3, 5, &[4]);
        assert_eq!(memory.len(), 3);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let batch = memory.sample(64, &mut rng, Device::Cpu);
        let rewards = Vec::<f32>::try_from(&batch.rewards).unwrap();
        let observations = Vec::<f32>::try_from(batch.observations.floats.flatten(0, -1)).unwrap();
        let next = Vec::<f32>::try_from(batch.next_observations.floats.flatten(0, -1)).unwrap();
        let terminals = Vec::<f32>::try_from(&batch.terminals).unwrap();
        for (i, &r) in rewards.iter().enumerate() {
            assert!((2.0..=4.0).contains(&r), "only the newest 3 remain: {r}");
            assert_eq!(observations[2 * i], r);
            assert_eq!(next[2 * i], r + 1.0);
            assert_eq!(terminals[i], if r == 4.0 { 1.0 } else { 0.0 });
        }
        assert_eq!(memory.memory_bytes(), 4 * (6 + 3 + 3 + 6 + 3 + 3 + 3 + 3));

        let saved: HashMap<String, Tensor> = memory.state().into_iter().collect();
        let mut restored = ReplayMemory::new(3, InputShape::floats(2), 1);
        restored.load_state(&saved).unwrap();
        let mut a = ChaCha8Rng::seed_from_u64(1);
        let mut b = ChaCha8Rng::seed_from_u64(1);
        let (x, y) = (
            memory.sample(8, &mut a, Device::Cpu),
            restored.sample(8, &mut b, Device::Cpu),
        );
        assert!(x.observations.floats.equal(&y.observations.floats) && x.rewards.equal(&y.rewards));
        let too_small = ReplayMemory::new(2, InputShape::floats(2), 1)
            .load_state(&saved)
            .unwrap_err();
        assert!(too_small.0.contains("memory_size 2"), "{too_small}");
        let wider = ReplayMemory::new(3, InputShape::floats(5), 1)
            .load_state(&saved)
            .unwrap_err();
        assert!(wider.0.contains("observations"), "{wider}");
    }

    #[test]
    fn windows_are_consecutive_steps_and_never_wrap_past_the_newest() {
        // Capacity 6 after 9 steps: steps 3 … 8 remain, the oldest (3) in slot 3.
        let memory = filled(6, 9, &[5]);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let windows = memory.sample_windows(200, 3, &mut rng, Device::Cpu);
        assert_eq!(windows.next.floats.size(), [200, 3, 2]);
        assert_eq!(windows.actions.size(), [200, 3, 1]);
        let first = Vec::<f32>::try_from(windows.first.floats.select(1, 0)).unwrap();
        let next = Vec::<f32>::try_from(windows.next.floats.select(2, 0).flatten(0, -1)).unwrap();
        let rewards = Vec::<f32>::try_from(windows.rewards.flatten(0, -1)).unwrap();
        let ends = Vec::<i64>::try_from(windows.ends.flatten(0, -1)).unwrap();
        let omega = Vec::<i64>::try_from(windows.omega.flatten(0, -1)).unwrap();
        let mut starts = std::collections::BTreeSet::new();
        for (w, &t) in first.iter().enumerate() {
            starts.insert(t as i64);
            for i in 0..3 {
                let step = t as usize + i;
                assert_eq!(rewards[3 * w + i], step as f32);
                assert_eq!(
                    next[3 * w + i],
                    step as f32 + 1.0,
                    "x_{} of the window",
                    i + 1
                );
                assert_eq!(ends[3 * w + i], i64::from(step == 5));
                assert_eq!(omega[3 * w + i], (step % 3) as i64);
            }
        }
        // Windows start at steps 3 … 6: a start at 7 would need step 9, which is not there.
        assert_eq!(starts.into_iter().collect::<Vec<_>>(), vec![3, 4, 5, 6]);
    }

    /// Steps `from..to` of trajectory `id`: x = (id, k), x′ = (id, k + 1), no episode end.
    fn push_trajectory(memory: &mut ReplayMemory, id: usize, steps: std::ops::Range<usize>) {
        for k in steps {
            let (id, x) = (id as f32, k as f32);
            memory.push(&Transition {
                observation: &floats(&[id, x]),
                action: &[0.0],
                reward: 0.0,
                next_observation: &floats(&[id, x + 1.0]),
                terminal: false,
                end: false,
                delays: Some(Delays {
                    omega: 9,
                    alpha: 1,
                    kappa: 0,
                }),
            });
        }
    }

    /// Samples windows of 4 and checks that the states x₀ … x_n of each window's valid part
    /// (delays long enough that only a break of the trajectory ends it) continue one another;
    /// returns how many windows stopped short of 4.
    fn check_valid_parts_are_one_trajectory(memory: &ReplayMemory, seed: u64) -> usize {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let windows = memory.sample_windows(256, 4, &mut rng, Device::Cpu);
        let n = crate::dcac::valid_length(&windows.omega, &windows.alpha, &windows.ends);
        let n = Vec::<i64>::try_from(n).unwrap();
        let first = Vec::<f32>::try_from(windows.first.floats.flatten(0, -1)).unwrap();
        let next = Vec::<f32>::try_from(windows.next.floats.flatten(0, -1)).unwrap();
        for (w, &n) in n.iter().enumerate() {
            let (id, start) = (first[2 * w], first[2 * w + 1]);
            for i in 0..n as usize {
                let x = (next[8 * w + 2 * i], next[8 * w + 2 * i + 1]);
                assert_eq!(
                    x,
                    (id, start + i as f32 + 1.0),
                    "window from {id}:{start}, valid length {n}: x_{} belongs elsewhere",
                    i + 1
                );
            }
        }
        n.iter().filter(|&&n| n < 4).count()
    }

    #[test]
    fn windows_stop_where_batches_of_two_workers_interleave() {
        let mut memory = ReplayMemory::new(100, InputShape::floats(2), 1);
        for batch in 0..4 {
            let steps = 5 * batch..5 * (batch + 1);
            push_trajectory(&mut memory, 1, steps.clone());
            push_trajectory(&mut memory, 2, steps);
        }
        let cut = check_valid_parts_are_one_trajectory(&memory, 7);
        assert!(cut > 0, "some windows cross from one worker to the other");
    }

    #[test]
    fn windows_stop_at_a_dropped_batch() {
        let mut memory = ReplayMemory::new(100, InputShape::floats(2), 1);
        push_trajectory(&mut memory, 1, 0..6);
        push_trajectory(&mut memory, 1, 12..18); // steps 6 … 11 never arrived
        let cut = check_valid_parts_are_one_trajectory(&memory, 8);
        assert!(cut > 0);
    }

    #[test]
    fn windows_stop_where_a_resumed_run_began_a_new_episode() {
        // The run stopped mid-episode (no end flag) and its checkpoint kept the memory.
        let mut memory = ReplayMemory::new(100, InputShape::floats(2), 1);
        push_trajectory(&mut memory, 1, 0..6);
        let saved: HashMap<String, Tensor> = memory.state().into_iter().collect();
        let mut resumed = ReplayMemory::new(100, InputShape::floats(2), 1);
        resumed.load_state(&saved).unwrap();
        // The resumed run starts with a reset.
        push_trajectory(&mut resumed, 2, 0..6);
        let cut = check_valid_parts_are_one_trajectory(&resumed, 9);
        assert!(cut > 0);
        // A trajectory that does continue is not cut: windows starting at 0 … 2 of the
        // first run keep all 4 states.
        let mut whole = ReplayMemory::new(100, InputShape::floats(2), 1);
        push_trajectory(&mut whole, 1, 0..3);
        push_trajectory(&mut whole, 1, 3..7);
        assert_eq!(check_valid_parts_are_one_trajectory(&whole, 10), 0);
    }

    const SHAPE: ImageShape = ImageShape { depth: 3, side: 2 };

    /// A frame of `SHAPE` whose four bytes name it.
    fn frame(id: u32) -> Vec<u8> {
        id.to_le_bytes().to_vec()
    }

    /// Pushes episodes of `lengths` steps as an image env makes them (the reset stack is the
    /// first frame three times, each step shifts in a new frame) — or, with `unrelated`, stacks
    /// that share nothing — and returns the stacks of x and x′ of every step, by step number
    /// (the step's reward).
    fn push_episodes(
        memory: &mut ReplayMemory,
        lengths: &[usize],
        unrelated: bool,
    ) -> Vec<(Vec<u8>, Vec<u8>)> {
        let mut pushed = Vec::new();
        let mut fresh = 0u32;
        let mut new_frame = || {
            fresh += 1;
            frame(fresh)
        };
        for &length in lengths {
            let first = new_frame();
            let mut stack = [first.clone(), first.clone(), first].concat();
            for k in 0..length {
                let next = if unrelated {
                    (0..SHAPE.depth).flat_map(|_| new_frame()).collect()
                } else {
                    [&stack[4..], &new_frame()].concat()
                };
                let observation = |images: &Vec<u8>| Observation {
                    floats: vec![pushed.len() as f32],
                    images: Some(images.clone()),
                };
                memory.push(&Transition {
                    observation: &observation(&stack),
                    action: &[0.0],
                    reward: pushed.len() as f64,
                    next_observation: &observation(&next),
                    terminal: false,
                    end: k + 1 == length,
                    delays: None,
                });
                pushed.push((stack, next.clone()));
                stack = next;
            }
        }
        pushed
    }

    /// Every sampled stack is the one pushed with that step; returns the steps seen.
    fn check_samples(
        memory: &ReplayMemory,
        pushed: &[(Vec<u8>, Vec<u8>)],
        seed: u64,
    ) -> Vec<usize> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let batch = memory.sample(64, &mut rng, Device::Cpu);
        let bytes = |t: &Option<Tensor>| {
            let t = t.as_ref().expect("image stacks");
            assert_eq!(t.size()[1..], [3, 2, 2]);
            Vec::<u8>::try_from(t.flatten(0, -1)).unwrap()
        };
        let (x, next) = (
            bytes(&batch.observations.images),
            bytes(&batch.next_observations.images),
        );
        let steps = Vec::<f32>::try_from(&batch.rewards).unwrap();
        steps
            .iter()
            .enumerate()
            .map(|(i, &step)| {
                let step = step as usize;
                let stack = |all: &[u8]| all[i * 12..(i + 1) * 12].to_vec();
                assert_eq!(stack(&x), pushed[step].0, "x of step {step}");
                assert_eq!(stack(&next), pushed[step].1, "x′ of step {step}");
                step
            })
            .collect()
    }

    #[test]
    fn image_stacks_are_stored_as_their_frames_once_and_rebuilt_exactly() {
        let input = InputShape {
            floats: 1,
            images: Some(SHAPE),
        };
        let mut memory = ReplayMemory::new(100, input, 1);
        let pushed = push_episodes(&mut memory, &[7, 5], false);
        // One frame a step plus each episode's first frame, where whole stacks would take six.
        assert_eq!(memory.frames_held(), Some(7 + 5 + 2));
        check_samples(&memory, &pushed, 3);

        // A full memory keeps the newest steps and their frames, and a checkpoint of it
        // samples the same stacks.
        let mut small = ReplayMemory::new(6, input, 1);
        let pushed = push_episodes(&mut small, &[4, 9, 3], false);
        assert_eq!(small.len(), 6);
        let seen = check_samples(&small, &pushed, 4);
        assert!(
            seen.iter().all(|&step| step >= pushed.len() - 6),
            "{seen:?}"
        );
        // Through a checkpoint file: the frames stay bytes.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("memory.safetensors");
        super::super::checkpoint::write(&path, &small.state(), Default::default()).unwrap();
        let saved = super::super::checkpoint::TensorFile::read(&path)
            .unwrap()
            .tensors;
        let mut restored = ReplayMemory::new(6, input, 1);
        restored.load_state(&saved).unwrap();
        assert_eq!(restored.frames_held(), small.frames_held());
        assert_eq!(
            check_samples(&restored, &pushed, 5),
            check_samples(&small, &pushed, 5)
        );
        let lidar_run = ReplayMemory::new(6, InputShape::floats(1), 1)
            .load_state(&saved)
            .unwrap_err();
        assert!(lidar_run.0.contains("image stacks"), "{lidar_run}");

        // Stacks that share no frame need more frames than the ring holds: the oldest steps
        // go with their frames, and what remains is still exact.
        let mut strained = ReplayMemory::new(6, input, 1);
        let pushed = push_episodes(&mut strained, &[20], true);
        assert!(
            strained.len() < 6 && !strained.is_empty(),
            "{}",
            strained.len()
        );
        check_samples(&strained, &pushed, 6);
    }
}
