//! Replay memory of transitions (s, a, r, s′, terminal) with uniform sampling. A terminal
//! transition ends its episode (no bootstrap); a truncated one keeps its real s′, so episode
//! boundaries are respected without extra bookkeeping.

use std::collections::HashMap;

use rand::{Rng, RngExt};
use tch::{Device, Tensor};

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

/// A ring buffer of the newest `capacity` transitions, in flat arrays.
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
    len: usize,
    /// Slot the next transition goes to.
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

    /// Bytes its arrays take.
    pub fn memory_bytes(&self) -> usize {
        std::mem::size_of::<f32>()
            * (self.observations.len()
                + self.actions.len()
                + self.rewards.len()
                + self.next_observations.len()
                + self.terminals.len())
    }

    /// Stores a transition, replacing the oldest when full.
    pub fn push(
        &mut self,
        observation: &[f32],
        action: &[f32],
        reward: f64,
        next_observation: &[f32],
        terminal: bool,
    ) {
        let (o, a, k) = (self.observation_dim, self.action_dim, self.next);
        self.observations[k * o..(k + 1) * o].copy_from_slice(observation);
        self.actions[k * a..(k + 1) * a].copy_from_slice(action);
        self.rewards[k] = reward as f32;
        self.next_observations[k * o..(k + 1) * o].copy_from_slice(next_observation);
        self.terminals[k] = if terminal { 1.0 } else { 0.0 };
        self.next = (k + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// The filled part of every array, the fill level and the next slot: what a checkpoint
    /// saves so that a resumed run samples exactly what the original would have.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let rows = |source: &[f32], width: usize| {
            Tensor::from_slice(&source[..self.len * width]).view([self.len as i64, width as i64])
        };
        vec![
            (
                "observations".into(),
                rows(&self.observations, self.observation_dim),
            ),
            ("actions".into(), rows(&self.actions, self.action_dim)),
            ("rewards".into(), rows(&self.rewards, 1)),
            (
                "next_observations".into(),
                rows(&self.next_observations, self.observation_dim),
            ),
            ("terminals".into(), rows(&self.terminals, 1)),
            (
                "fill".into(),
                Tensor::from_slice(&[self.len as i64, self.next as i64]),
            ),
        ]
    }

    /// Restores [`ReplayMemory::state`]; says what does not fit otherwise.
    pub fn load_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), String> {
        let fill = saved.get("fill").ok_or("`fill` is missing")?;
        let (len, next) = (
            fill.int64_value(&[0]) as usize,
            fill.int64_value(&[1]) as usize,
        );
        if len > self.capacity || next >= self.capacity.max(1) {
            return Err(format!(
                "it holds {len} transitions, more than this run's memory_size {}",
                self.capacity
            ));
        }
        let (o, a) = (self.observation_dim, self.action_dim);
        for (name, width, target) in [
            ("observations", o, &mut self.observations),
            ("actions", a, &mut self.actions),
            ("rewards", 1, &mut self.rewards),
            ("next_observations", o, &mut self.next_observations),
            ("terminals", 1, &mut self.terminals),
        ] {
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

    /// `size` transitions drawn uniformly (with replacement).
    pub fn sample(&self, size: usize, rng: &mut impl Rng, device: Device) -> Batch {
        assert!(!self.is_empty(), "sampling an empty replay memory");
        let picks: Vec<usize> = (0..size).map(|_| rng.random_range(0..self.len)).collect();
        // Rows of `width` floats: a matrix `[size, width]`, or a vector `[size]` for scalars.
        let gather = |source: &[f32], width: usize, matrix: bool| {
            let mut out = Vec::with_capacity(size * width);
            for &k in &picks {
                out.extend_from_slice(&source[k * width..(k + 1) * width]);
            }
            let rows = Tensor::from_slice(&out);
            let shaped = if matrix {
                rows.view([size as i64, width as i64])
            } else {
                rows
            };
            shaped.to_device(device)
        };
        Batch {
            observations: gather(&self.observations, self.observation_dim, true),
            actions: gather(&self.actions, self.action_dim, true),
            rewards: gather(&self.rewards, 1, false),
            next_observations: gather(&self.next_observations, self.observation_dim, true),
            terminals: gather(&self.terminals, 1, false),
        }
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;

    #[test]
    fn keeps_the_newest_transitions_and_samples_whole_ones() {
        let mut memory = ReplayMemory::new(3, 2, 1);
        for k in 0..5 {
            let x = k as f32;
            memory.push(&[x, x], &[-x], f64::from(x), &[x + 1.0, x + 1.0], k == 4);
        }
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
        assert_eq!(memory.memory_bytes(), 4 * (6 + 3 + 3 + 6 + 3));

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
}
