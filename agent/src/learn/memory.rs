//! Replay memory of steps (x, a, r, x′, terminal, end, delays of x′) in flat ring arrays, with
//! uniform sampling of single transitions (SAC) or of windows of K consecutive steps (DCAC,
//! RTAC with K = 1). A terminal step ends its episode without bootstrap; a truncated one keeps
//! its real x′; `end` marks both, so windows know where an episode stops.

use std::collections::HashMap;

use rand::{Rng, RngExt};
use tch::{Device, Tensor};

use crate::env::Delays;

/// One step as the training loop stores it.
#[derive(Clone, Copy, Debug)]
pub struct Transition<'a> {
    pub observation: &'a [f32],
    pub action: &'a [f32],
    pub reward: f64,
    pub next_observation: &'a [f32],
    /// The episode ended by the world's rules: no bootstrap from x′.
    pub terminal: bool,
    /// The episode ended here, terminal or truncated.
    pub end: bool,
    /// ω and α of x′ (delayed envs).
    pub delays: Option<Delays>,
}

/// A batch on the learner's device: `[batch, dim]` observations and actions, `[batch]`
/// rewards and terminals (1 where the episode ended by the world's rules).
#[derive(Debug)]
pub struct Batch {
    pub observations: Tensor,
    pub actions: Tensor,
    pub rewards: Tensor,
    pub next_observations: Tensor,
    pub terminals: Tensor,
}

/// Windows of K consecutive steps t … t+K−1: x₀ = x_t and, for i = 1 … K, xᵢ = x′ of step
/// t+i−1 with its transition's reward, flags and delays.
#[derive(Debug)]
pub struct Windows {
    /// x₀, `[B, obs]`.
    pub first: Tensor,
    /// x₁ … x_K, `[B, K, obs]`.
    pub next: Tensor,
    /// a₀ … a_{K−1}, `[B, K, act]`.
    pub actions: Tensor,
    /// r₀ … r_{K−1}, `[B, K]`.
    pub rewards: Tensor,
    /// 1 where the transition into xᵢ was terminal, `[B, K]`.
    pub terminals: Tensor,
    /// 1 where the transition into xᵢ ended the episode, `[B, K]` int64.
    pub ends: Tensor,
    /// ωᵢ and αᵢ of x₁ … x_K, `[B, K]` int64.
    pub omega: Tensor,
    pub alpha: Tensor,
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
    len: usize,
    /// Slot the next step goes to.
    next: usize,
}

impl ReplayMemory {
    pub fn new(capacity: usize, observation_dim: usize, action_dim: usize) -> Self {
        assert!(
            capacity > 0,
            "a replay memory holds at least one transition"
        );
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

    /// The arrays, named, with their widths (floats per step).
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

    /// Bytes its arrays take.
    pub fn memory_bytes(&self) -> usize {
        let floats: usize = self.arrays().iter().map(|(_, _, array)| array.len()).sum();
        std::mem::size_of::<f32>() * floats
    }

    /// Stores a step, replacing the oldest when full.
    pub fn push(&mut self, step: &Transition<'_>) {
        let (o, a, k) = (self.observation_dim, self.action_dim, self.next);
        let flag = |on: bool| if on { 1.0 } else { 0.0 };
        let delays = step.delays.unwrap_or_default();
        self.observations[k * o..(k + 1) * o].copy_from_slice(step.observation);
        self.actions[k * a..(k + 1) * a].copy_from_slice(step.action);
        self.rewards[k] = step.reward as f32;
        self.next_observations[k * o..(k + 1) * o].copy_from_slice(step.next_observation);
        self.terminals[k] = flag(step.terminal);
        self.ends[k] = flag(step.end);
        self.omega[k] = delays.omega as f32;
        self.alpha[k] = delays.alpha as f32;
        self.next = (k + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// The slot of the step `age` places after the oldest one.
    fn slot(&self, age: usize) -> usize {
        let oldest = if self.len < self.capacity {
            0
        } else {
            self.next
        };
        (oldest + age) % self.capacity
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

    /// `size` transitions drawn uniformly (with replacement).
    pub fn sample(&self, size: usize, rng: &mut impl Rng, device: Device) -> Batch {
        assert!(!self.is_empty(), "sampling an empty replay memory");
        let slots: Vec<usize> = (0..size).map(|_| rng.random_range(0..self.len)).collect();
        let rows = |source: &[f32], width| Self::gather(source, width, &slots, device);
        Batch {
            observations: rows(&self.observations, self.observation_dim),
            actions: rows(&self.actions, self.action_dim),
            rewards: rows(&self.rewards, 1).squeeze_dim(1),
            next_observations: rows(&self.next_observations, self.observation_dim),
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
        // `[B, K, width]` rows, or `[B, K]` for the one-float fields.
        let per_step = |source: &[f32], width: usize| {
            Self::gather(source, width, &steps, device).view([b, k, width as i64])
        };
        let scalars = |source: &[f32]| per_step(source, 1).squeeze_dim(2);
        let as_int = |t: Tensor| t.to_kind(tch::Kind::Int64);
        Windows {
            first: Self::gather(&self.observations, self.observation_dim, &first, device),
            next: per_step(&self.next_observations, self.observation_dim),
            actions: per_step(&self.actions, self.action_dim),
            rewards: scalars(&self.rewards),
            terminals: scalars(&self.terminals),
            ends: as_int(scalars(&self.ends)),
            omega: as_int(scalars(&self.omega)),
            alpha: as_int(scalars(&self.alpha)),
        }
    }

    /// The filled part of every array, the fill level and the next slot: what a checkpoint
    /// saves so that a resumed run samples exactly what the original would have.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut state: Vec<(String, Tensor)> = self
            .arrays()
            .iter()
            .map(|&(name, width, source)| {
                let rows = Tensor::from_slice(&source[..self.len * width])
                    .view([self.len as i64, width as i64]);
                (name.to_string(), rows)
            })
            .collect();
        state.push((
            "fill".into(),
            Tensor::from_slice(&[self.len as i64, self.next as i64]),
        ));
        state
    }

    /// Restores [`ReplayMemory::state`]; says what does not fit otherwise.
    pub fn load_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), String> {
        let fill = saved.get("fill").ok_or("`fill` is missing")?;
        let (len, next) = (
            fill.int64_value(&[0]) as usize,
            fill.int64_value(&[1]) as usize,
        );
        if len > self.capacity || next >= self.capacity {
            return Err(format!(
                "it holds {len} transitions, more than this run's memory_size {}",
                self.capacity
            ));
        }
        for (name, width, target) in self.arrays_mut() {
            let rows = saved.get(name).ok_or(format!("`{name}` is missing"))?;
            if rows.size() != [len as i64, width as i64] {
                return Err(format!(
                    "`{name}` has shape {:?}, expected [{len}, {width}]",
                    rows.size()
                ));
            }
            let values = Vec::<f32>::try_from(rows.flatten(0, -1)).map_err(|e| e.to_string())?;
            target[..len * width].copy_from_slice(&values);
        }
        self.len = len;
        self.next = next;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// Step k: x = (k, k), a = −k, r = k, x′ = (k+1, k+1); ω = k mod 3, α = 1.
    fn filled(capacity: usize, steps: usize, end_at: &[usize]) -> ReplayMemory {
        let mut memory = ReplayMemory::new(capacity, 2, 1);
        for k in 0..steps {
            let x = k as f32;
            memory.push(&Transition {
                observation: &[x, x],
                action: &[-x],
                reward: f64::from(x),
                next_observation: &[x + 1.0, x + 1.0],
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
        let observations = Vec::<f32>::try_from(batch.observations.flatten(0, -1)).unwrap();
        let next = Vec::<f32>::try_from(batch.next_observations.flatten(0, -1)).unwrap();
        let terminals = Vec::<f32>::try_from(&batch.terminals).unwrap();
        for (i, &r) in rewards.iter().enumerate() {
            assert!((2.0..=4.0).contains(&r), "only the newest 3 remain: {r}");
            assert_eq!(observations[2 * i], r);
            assert_eq!(next[2 * i], r + 1.0);
            assert_eq!(terminals[i], if r == 4.0 { 1.0 } else { 0.0 });
        }
        assert_eq!(memory.memory_bytes(), 4 * (6 + 3 + 3 + 6 + 3 + 3 + 3 + 3));

        let saved: HashMap<String, Tensor> = memory.state().into_iter().collect();
        let mut restored = ReplayMemory::new(3, 2, 1);
        restored.load_state(&saved).unwrap();
        let mut a = ChaCha8Rng::seed_from_u64(1);
        let mut b = ChaCha8Rng::seed_from_u64(1);
        let (x, y) = (
            memory.sample(8, &mut a, Device::Cpu),
            restored.sample(8, &mut b, Device::Cpu),
        );
        assert!(x.observations.equal(&y.observations) && x.rewards.equal(&y.rewards));
        let too_small = ReplayMemory::new(2, 2, 1).load_state(&saved).unwrap_err();
        assert!(too_small.contains("memory_size 2"), "{too_small}");
        let wider = ReplayMemory::new(3, 5, 1).load_state(&saved).unwrap_err();
        assert!(wider.contains("observations"), "{wider}");
    }

    #[test]
    fn windows_are_consecutive_steps_and_never_wrap_past_the_newest() {
        // Capacity 6 after 9 steps: steps 3 … 8 remain, the oldest (3) in slot 3.
        let memory = filled(6, 9, &[5]);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let windows = memory.sample_windows(200, 3, &mut rng, Device::Cpu);
        assert_eq!(windows.next.size(), [200, 3, 2]);
        assert_eq!(windows.actions.size(), [200, 3, 1]);
        let first = Vec::<f32>::try_from(windows.first.select(1, 0)).unwrap();
        let next = Vec::<f32>::try_from(windows.next.select(2, 0).flatten(0, -1)).unwrap();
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
}
