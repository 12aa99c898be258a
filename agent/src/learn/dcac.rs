//! DCAC's n-step soft value target (Bouteiller et al. 2021, "Reinforcement Learning with Random
//! Delays"; thesis ch. 4). A sample is a window of augmented states x₀ … x_K; the actions in
//! their buffers that were chosen from x₀ on are resampled with the current policy (giving
//! x*ᵢ), which is only sound while those actions cannot have influenced what xᵢ shows.

use tch::{Kind, Tensor};

/// Def. 11–12, the longest valid sub-trajectory: state i (1 ≤ i ≤ K) shows nothing of the
/// actions resampled from x₀ on when ωᵢ + αᵢ ≥ i, and belongs to x₀'s episode when no
/// transition before it ended the episode. n is the number of leading states that all qualify
/// (a state further on that qualifies again does not count: that would leak a term past n).
///
/// `omega`, `alpha`: `[B, K]`, the delays of x₁ … x_K. `ends`: `[B, K]`, 1 where the
/// transition into xᵢ ended the episode. Returns n, `[B]`, int64 in 1 ..= K.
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
        .clamp_min(1)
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
    /// (terminal: into a terminal state, no bootstrap). `next_values`: `[B, K]`,
    /// min_j V̄_j(x*ᵢ) of x₁ … x_K. `n`: `[B]` from [`valid_length`]. Every term past n is
    /// masked out.
    pub fn value(
        &self,
        rewards: &Tensor,
        log_probs: &Tensor,
        terminals: &Tensor,
        next_values: &Tensor,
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
        let bootstrap = next_values.gather(1, &last, false).squeeze_dim(1);
        let done = terminals.gather(1, &last, false).squeeze_dim(1);
        let gamma_n = Tensor::full_like(&bootstrap, gamma).pow(&n.to_kind(Kind::Float));
        sum + gamma_n * (1.0 - done) * bootstrap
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
        let next_values = floats(&[[10.0, 20.0, 40.0], [10.0, 20.0, 40.0], [10.0, 20.0, 40.0]]);
        let n = Tensor::from_slice(&[1i64, 3, 2]);
        let value = target.value(&rewards, &log_probs, &terminals, &next_values, &n);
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
}
