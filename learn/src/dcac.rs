//! DCAC's n-step soft value target (Bouteiller et al. 2021, "Reinforcement Learning with Random
//! Delays"; thesis ch. 4). A sample is a window of augmented states x₀ … x_K; the actions in
//! their buffers that were chosen from x₀ on are resampled with the current policy (giving
//! x*ᵢ), which is only sound while those actions cannot have influenced what xᵢ shows.

use crate::config::ConfigError;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

use super::learner::{
    BuildError, Learner, NetworkState, Networks, UpdateReport, ensemble_loss, minimum,
};
use super::memory::{ReplayMemory, Windows};
use super::model::{ObservationBatch, VCritic};
use super::phases::PhaseClock;
use crate::config::{Algorithm, LearnerConfig};
use env::ObservationSpace;
use policy::InputShape;

/// Def. 11–12, the longest valid sub-trajectory: state i (1 ≤ i ≤ K) shows nothing of the
/// actions resampled from x₀ on when ωᵢ + αᵢ ≥ i, and belongs to x₀'s episode when no
/// transition before it ended the episode. n is the number of leading states that all qualify
/// (a state further on that qualifies again does not count: that would leak a term past n).
///
/// `omega`, `alpha`: `[B, K]`, the delays of x₁ … x_K. `ends`: `[B, K]`, 1 where the
/// transition into xᵢ ended the episode (or the trajectory breaks after it). Returns n, `[B]`,
/// int64 in 0 ..= K; n ≥ 1 wherever the total delay ω₁ + α₁ ≥ 1, which
/// [`Learning::remember`](crate::learning::Learning::remember) makes sure of.
pub fn valid_length(omega: &Tensor, alpha: &Tensor, ends: &Tensor) -> Tensor {
    let k = omega.size()[1];
    let index = Tensor::arange_start(1, k + 1, (Kind::Int64, omega.device()));
    let unseen = (omega + alpha).ge_tensor(&index).to_kind(Kind::Int64);
    // State i is in the episode if none of the transitions 1 … i−1 ended it.
    let ended_before = ends.to_kind(Kind::Int64).cumsum(1, Kind::Int64) - ends.to_kind(Kind::Int64);
    let same_episode = ended_before.eq(0).to_kind(Kind::Int64);
    (unseen * same_episode)
        .cumprod(1, Kind::Int64)
        .sum_dim_intlist(1, false, Kind::Int64)
}

/// The constants of the soft target: discount γ, reward scale s, entropy scale e.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SoftTarget {
    pub gamma: f64,
    pub reward_scale: f64,
    pub entropy_scale: f64,
}

impl SoftTarget {
    /// Def. 13, the target of the state-value critics:
    /// v̂ = Σ_{i<n} γⁱ (s·rᵢ − e·log π(a*ᵢ|x*ᵢ)) + γⁿ (1 − dₙ) min_j V̄_j(x*ₙ).
    ///
    /// `rewards`, `log_probs`, `terminals`: `[B, K]`, for the transitions out of x₀ … x_{K−1}
    /// (terminal: into a terminal state, no bootstrap). `bootstrap`: `[B]`, min_j V̄_j(x*ₙ),
    /// the value of each row's n-th state. `n`: `[B]` from [`valid_length`]. Every term past n
    /// is masked out.
    pub fn value(
        &self,
        rewards: &Tensor,
        log_probs: &Tensor,
        terminals: &Tensor,
        bootstrap: &Tensor,
        n: &Tensor,
    ) -> Tensor {
        let Self {
            gamma,
            reward_scale,
            entropy_scale,
        } = *self;
        let k = rewards.size()[1];
        let device = rewards.device();
        let index = Tensor::arange(k, (Kind::Int64, device));
        let within = index
            .unsqueeze(0)
            .lt_tensor(&n.unsqueeze(1))
            .to_kind(Kind::Float);
        let discounts = Tensor::full([k], gamma, (Kind::Float, device)).pow(&index);
        let soft_rewards = reward_scale * rewards - entropy_scale * log_probs;
        let sum =
            (within * discounts.unsqueeze(0) * soft_rewards).sum_dim_intlist(1, false, Kind::Float);
        let last = (n - 1).unsqueeze(1);
        let done = terminals.gather(1, &last, false).squeeze_dim(1);
        let gamma_n = Tensor::full_like(bootstrap, gamma).pow(&n.to_kind(Kind::Float));
        sum + gamma_n * (1.0 - done) * bootstrap
    }
}

/// Where the resampled actions sit in an observation: its last action buffer, oldest first.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BufferLayout {
    /// First float of the buffer.
    pub offset: usize,
    /// Actions it holds.
    pub len: usize,
    pub action_dim: usize,
}

impl BufferLayout {
    /// The last segment named `actions` of `space` (a delayed env's buffer comes after the
    /// inner env's).
    pub fn find(space: &ObservationSpace, action_dim: usize) -> Option<Self> {
        let (offset, floats) = space.last_segment("actions")?;
        (action_dim > 0 && floats % action_dim == 0 && floats > 0).then_some(Self {
            offset,
            len: floats / action_dim,
            action_dim,
        })
    }

    /// `x` (`[B, obs]`) with its newest `newest.len()` buffered actions replaced by `newest`
    /// (each `[B, act]`, oldest first).
    pub fn replace_newest(&self, x: &Tensor, newest: &[Tensor]) -> Tensor {
        let start = (self.offset + (self.len - newest.len()) * self.action_dim) as i64;
        let end = (self.offset + self.len * self.action_dim) as i64;
        let width = x.size()[1];
        let mut parts = vec![x.narrow(1, 0, start)];
        parts.extend(newest.iter().map(Tensor::shallow_clone));
        parts.push(x.narrow(1, end, width - end));
        Tensor::cat(&parts, 1)
    }
}

/// RTAC and DCAC: twin state-value critics (or REDQ's ensemble of N) learned from windows of K
/// steps whose buffered actions are resampled with the current policy.
pub struct Dcac {
    config: LearnerConfig,
    nets: Networks<VCritic>,
    buffer: BufferLayout,
    /// K: 1 for RTAC, the buffer's length for DCAC.
    window: usize,
}

impl Dcac {
    pub fn new(
        space: &ObservationSpace,
        action_dim: usize,
        config: LearnerConfig,
        device: Device,
    ) -> Result<Self, BuildError> {
        let buffer = BufferLayout::find(space, action_dim).ok_or_else(|| {
            ConfigError(format!(
                "RTAC and DCAC resample the action buffer, and this observation has none ({space})"
            ))
        })?;
        let window = match config.algorithm {
            Algorithm::Rtac => 1,
            Algorithm::Dcac => buffer.len,
            Algorithm::Sac => {
                return Err(ConfigError("Dcac::new is for algorithm rtac or dcac".into()).into());
            }
        };
        let architecture = config.architecture(InputShape::from(space));
        let nets = Networks::new(&architecture, action_dim, &config, device, |path| {
            VCritic::new(path, &architecture)
        })?;
        Ok(Self {
            config,
            nets,
            buffer,
            window,
        })
    }

    /// K, the window length.
    pub fn window(&self) -> usize {
        self.window
    }

    /// x*₁ … x*_K (`[B, K, …]`) and log π(a*ᵢ|x*ᵢ) for i = 0 … K−1 (`[B, K]`): a*₀ ~ π(·|x₀),
    /// then each x*ᵢ is xᵢ with the i newest buffered actions — a₀ … a_{i−1}, chosen from x₀
    /// on — replaced by a*₀ … a*_{i−1}, and a*ᵢ ~ π(·|x*ᵢ). Gradients flow through the a*.
    /// Only the floats change: the images of x*ᵢ are those of xᵢ.
    fn resample(&self, windows: &Windows) -> (ObservationBatch, Tensor) {
        let mut state = windows.first.shallow_clone();
        let mut resampled = Vec::with_capacity(self.window);
        let mut log_probs = Vec::with_capacity(self.window);
        let mut floats = Vec::with_capacity(self.window);
        for i in 0..self.window {
            let (action, log_prob) = self.nets.actor.sample(&state);
            resampled.push(action);
            log_probs.push(log_prob);
            let next = windows.next.select(1, i as i64);
            state = next.with_floats(self.buffer.replace_newest(&next.floats, &resampled));
            floats.push(state.floats.shallow_clone());
        }
        let states = windows.next.with_floats(Tensor::stack(&floats, 1));
        (states, Tensor::stack(&log_probs, 1))
    }

    /// Vⱼ(x) of each of `critics`.
    fn estimates<'a>(
        critics: impl IntoIterator<Item = &'a VCritic>,
        states: &ObservationBatch,
    ) -> Vec<Tensor> {
        critics.into_iter().map(|v| v.forward(states)).collect()
    }

    /// One gradient step of the critics, the actor and α, then the targets' Polyak step;
    /// `rng` draws REDQ's target subset.
    pub fn update_on(
        &mut self,
        windows: &Windows,
        rng: &mut ChaCha8Rng,
        clock: &mut PhaseClock,
    ) -> UpdateReport {
        let alpha = self.nets.entropy.alpha();
        let target = SoftTarget {
            gamma: self.config.gamma,
            reward_scale: self.config.reward_scale,
            entropy_scale: alpha.double_value(&[0]),
        };
        let (states, log_probs) = self.resample(windows);
        let n = valid_length(&windows.omega, &windows.alpha, &windows.ends);
        // The target bootstraps from x*ₙ alone: the critics evaluate each row's n-th state, not
        // all K of them.
        let bootstrap_states = states.at_steps(&(&n - 1));
        clock.lap("resampling");
        let nets = &mut self.nets;
        // v̂ (Def. 13) with the minimum of the target critics (REDQ: of a random M of the N),
        // outside the graph.
        let value_target = tch::no_grad(|| {
            let targets = nets.target_subset(rng);
            let bootstrap = minimum(Self::estimates(targets, &bootstrap_states.detach()));
            target.value(
                &windows.rewards,
                &log_probs.detach(),
                &windows.terminals,
                &bootstrap,
                &n,
            )
        });
        clock.lap("target");
        // J_V = Σ_j ½ E[(V_j(x₀) − v̂)²]   (Huber's loss with `huber_delta`)
        let predictions = nets.critics.iter().map(|v| v.forward(&windows.first));
        let critic_loss = ensemble_loss(predictions, &value_target, self.config.huber_delta);
        clock.lap("critic loss");
        let gradients = nets.critic_optimizer.gradients(&critic_loss);
        clock.lap("critic backward");
        nets.critic_optimizer.step(gradients);
        clock.lap("critic Adam");

        // J_π = −E[v̂] with the live critics: the same n-step sum, its gradient flowing through
        // the resampled actions (their log-probabilities and the buffers of x*ᵢ); the live
        // critics' minimum (REDQ: their mean).
        let live_bootstrap = nets.actor_estimate(Self::estimates(&nets.critics, &bootstrap_states));
        let actor_loss = -target
            .value(
                &windows.rewards,
                &log_probs,
                &windows.terminals,
                &live_bootstrap,
                &n,
            )
            .mean(Kind::Float);
        clock.lap("actor loss");
        let gradients = nets.actor_optimizer.gradients(&actor_loss);
        clock.lap("actor backward");
        nets.actor_optimizer.step(gradients);
        clock.lap("actor Adam");
        let first_log_prob = log_probs.select(1, 0);
        nets.entropy.update(&first_log_prob);
        nets.polyak(&self.config);
        clock.lap("α and Polyak");
        UpdateReport {
            critic_loss: critic_loss.double_value(&[]),
            actor_loss: actor_loss.double_value(&[]),
            alpha: target.entropy_scale,
            entropy: -first_log_prob.mean(Kind::Float).double_value(&[]),
        }
    }
}

impl Learner for Dcac {
    fn config(&self) -> &LearnerConfig {
        &self.config
    }

    fn min_memory(&self) -> usize {
        self.window
    }

    fn update_timed(
        &mut self,
        memory: &ReplayMemory,
        rng: &mut ChaCha8Rng,
        clock: &mut PhaseClock,
    ) -> UpdateReport {
        let windows =
            memory.sample_windows(self.config.batch_size, self.window, rng, self.nets.device);
        clock.lap("sampling");
        let report = self.update_on(&windows, rng, clock);
        clock.lap("report");
        report
    }

    fn networks(&self) -> &dyn NetworkState {
        &self.nets
    }

    fn networks_mut(&mut self) -> &mut dyn NetworkState {
        &mut self.nets
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ints(rows: &[[i64; 3]]) -> Tensor {
        Tensor::from_slice2(rows)
    }

    fn floats(rows: &[[f32; 3]]) -> Tensor {
        Tensor::from_slice2(rows)
    }

    #[test]
    fn the_valid_length_stops_at_the_first_state_that_could_show_a_resampled_action() {
        let omega = ints(&[[0, 0, 3], [1, 1, 1], [0, 1, 2], [2, 2, 2]]);
        let alpha = ints(&[[1, 1, 1], [1, 1, 2], [1, 1, 1], [1, 1, 1]]);
        let ends = ints(&[[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 1, 0]]);
        let n = Vec::<i64>::try_from(valid_length(&omega, &alpha, &ends)).unwrap();
        // Row 0: ω+α = 1, 1, 4: state 2 fails (1 < 2); state 3 passes again but must not count.
        // Row 1: 2, 2, 3: all pass. Row 2: 1, 2, 3: all pass. Row 3: 3, 3, 3, but the
        // transition into state 2 ends the episode: state 3 is another episode's.
        assert_eq!(n, vec![1, 3, 3, 2]);
    }

    #[test]
    fn the_target_sums_the_first_n_soft_rewards_and_bootstraps_at_n() {
        let target = SoftTarget {
            gamma: 0.5,
            reward_scale: 2.0,
            entropy_scale: 0.1,
        };
        let rewards = floats(&[[1.0, 2.0, 4.0], [1.0, 2.0, 4.0], [1.0, 2.0, 4.0]]);
        let log_probs = floats(&[[-1.0, -2.0, -3.0], [-1.0, -2.0, -3.0], [-1.0, -2.0, -3.0]]);
        let terminals = floats(&[[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0]]);
        // The values of x*₁, x*₂, x*₃ are 10, 20, 40: each row's bootstrap is that of its x*ₙ.
        let bootstrap = Tensor::from_slice(&[10.0f32, 40.0, 20.0]);
        let n = Tensor::from_slice(&[1i64, 3, 2]);
        let value = target.value(&rewards, &log_probs, &terminals, &bootstrap, &n);
        let value = Vec::<f32>::try_from(value).unwrap();
        // Soft rewards s·r − e·log π: 2.1, 4.2, 8.3.
        // n = 1: 2.1 + 0.5 · 10 — nothing of steps 2 and 3 leaks in.
        let one = 2.1 + 0.5 * 10.0;
        // n = 3: 2.1 + 0.5 · 4.2 + 0.25 · 8.3 + 0.125 · 40.
        let three = 2.1 + 0.5 * 4.2 + 0.25 * 8.3 + 0.125 * 40.0;
        // n = 2 ending in a terminal state: 2.1 + 0.5 · 4.2, no bootstrap.
        let terminal = 2.1 + 0.5 * 4.2;
        for (got, want) in value.iter().zip([one, three, terminal]) {
            assert!((f64::from(*got) - want).abs() < 1e-5, "{got} vs {want}");
        }
    }

    #[test]
    fn resampling_replaces_exactly_the_actions_chosen_from_the_first_state_on() {
        // Observation: 2 floats, then a buffer of 3 actions of 1 float, then 1 float.
        let space = ObservationSpace::floats(&[("x", 2), ("actions", 3), ("tail", 1)]);
        let buffer = BufferLayout::find(&space, 1).unwrap();
        assert_eq!(
            buffer,
            BufferLayout {
                offset: 2,
                len: 3,
                action_dim: 1
            }
        );
        let x = Tensor::from_slice2(&[[10.0f32, 11.0, 1.0, 2.0, 3.0, 99.0]]);
        let a0 = Tensor::from_slice2(&[[-1.0f32]]);
        let a1 = Tensor::from_slice2(&[[-2.0f32]]);
        let one = Vec::<f32>::try_from(
            buffer
                .replace_newest(&x, &[a0.shallow_clone()])
                .flatten(0, -1),
        )
        .unwrap();
        assert_eq!(one, [10.0, 11.0, 1.0, 2.0, -1.0, 99.0]);
        let two =
            Vec::<f32>::try_from(buffer.replace_newest(&x, &[a0, a1]).flatten(0, -1)).unwrap();
        assert_eq!(two, [10.0, 11.0, 1.0, -1.0, -2.0, 99.0]);

        // In a DCAC learner, x*ᵢ carries a*₀ … a*_{i−1} in its newest slots, and nothing else of
        // xᵢ changes.
        tch::manual_seed(0);
        let config = LearnerConfig {
            algorithm: Algorithm::Dcac,
            hidden: vec![8],
            ..LearnerConfig::default()
        };
        let dcac = Dcac::new(&space, 1, config, Device::Cpu).unwrap();
        assert_eq!(dcac.window(), 3);
        let next = Tensor::from_slice(&[
            20.0f32, 21.0, 2.0, 3.0, 4.0, 98.0, // x₁
            30.0, 31.0, 3.0, 4.0, 5.0, 97.0, // x₂
            40.0, 41.0, 4.0, 5.0, 6.0, 96.0, // x₃
        ])
        .view([1, 3, 6]);
        let windows = Windows {
            first: ObservationBatch {
                floats: x,
                images: None,
            },
            next: ObservationBatch {
                floats: next,
                images: None,
            },
            actions: Tensor::zeros([1, 3, 1], (Kind::Float, Device::Cpu)),
            rewards: Tensor::zeros([1, 3], (Kind::Float, Device::Cpu)),
            terminals: Tensor::zeros([1, 3], (Kind::Float, Device::Cpu)),
            ends: Tensor::zeros([1, 3], (Kind::Int64, Device::Cpu)),
            omega: Tensor::zeros([1, 3], (Kind::Int64, Device::Cpu)),
            alpha: Tensor::ones([1, 3], (Kind::Int64, Device::Cpu)),
        };
        let (states, log_probs) = dcac.resample(&windows);
        assert_eq!(states.floats.size(), [1, 3, 6]);
        assert_eq!(log_probs.size(), [1, 3]);
        let s = Vec::<f32>::try_from(states.floats.flatten(0, -1)).unwrap();
        let a = [s[4], s[10], s[16]]; // a*₀ is the newest action of x*₁, and so on.
        assert_eq!(&s[0..4], &[20.0, 21.0, 2.0, 3.0]);
        assert_eq!(&s[6..9], &[30.0, 31.0, 3.0]);
        assert_eq!((s[9], s[10]), (a[0], a[1]));
        assert_eq!((s[14], s[15], s[16]), (a[0], a[1], a[2]));
        assert_eq!((s[5], s[11], s[17]), (98.0, 97.0, 96.0));
        assert!(a.iter().all(|v| v.abs() <= 1.0) && a[0] != 4.0, "{a:?}");
    }
}
