//! The matrix-product floor of an update: the GEMMs one SAC or DCAC update of the MLP networks
//! does, timed alone with the same kernels, device and threads. An update cannot run faster
//! than its products; the ratio to this floor is what the rest of the update costs.

use std::time::Instant;

use learn::{Algorithm, LearnerConfig};
use tch::{Device, Kind, Tensor};

/// One product `[m, k] · [k, n]`, with the operand libtorch reads transposed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Product {
    pub m: i64,
    pub k: i64,
    pub n: i64,
    pub transposed: Transposed,
}

/// Which operand of a product is a transposed view: BLAS kernels run at different speeds on
/// them, so the floor times each product in the layout the update makes it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Transposed {
    /// ∂x = g·W.
    Neither,
    /// ∂Wᵀ = xᵀ·g (addmm's backward for its second operand).
    Left,
    /// x·Wᵀ, W stored `[outputs, inputs]` (addmm in `linear`).
    Right,
}

impl Product {
    pub fn flops(&self) -> f64 {
        2.0 * (self.m * self.k * self.n) as f64
    }
}

/// Which products a pass over an MLP's linear layers `(inputs, outputs)` makes on `rows`.
#[derive(Clone, Copy)]
enum Pass {
    /// x·Wᵀ for each layer.
    Forward,
    /// The backward pass: ∂Wᵀ = xᵀ·g for each layer when `weights`, and ∂x = g·W for each
    /// layer whose input needs a gradient — all but the first when its input is data.
    Backward { weights: bool, first_input: bool },
}

/// The products of `times` passes over `layers` on `rows`, added to `all`.
fn repeat(times: usize, rows: i64, layers: &[(i64, i64)], pass: Pass, all: &mut Vec<Product>) {
    for _ in 0..times {
        for (index, &(inputs, outputs)) in layers.iter().enumerate() {
            match pass {
                Pass::Forward => all.push(Product {
                    m: rows,
                    k: inputs,
                    n: outputs,
                    transposed: Transposed::Right,
                }),
                Pass::Backward {
                    weights,
                    first_input,
                } => {
                    if weights {
                        all.push(Product {
                            m: inputs,
                            k: rows,
                            n: outputs,
                            transposed: Transposed::Left,
                        });
                    }
                    if index > 0 || first_input {
                        all.push(Product {
                            m: rows,
                            k: outputs,
                            n: inputs,
                            transposed: Transposed::Neither,
                        });
                    }
                }
            }
        }
    }
}

/// The linear layers of an MLP `inputs → hidden… → heads × outputs` (the actor has two heads,
/// its mean and its log σ, over one body).
fn mlp(inputs: i64, hidden: &[i64], outputs: i64, heads: usize) -> Vec<(i64, i64)> {
    let mut layers = Vec::new();
    let mut width = inputs;
    for &size in hidden {
        layers.push((width, size));
        width = size;
    }
    layers.extend(std::iter::repeat_n((width, outputs), heads));
    layers
}

/// The products of one update of `config`'s learner on observations of `observation` floats
/// and actions of `action`; DCAC with windows of `window`.
pub fn update_products(
    config: &LearnerConfig,
    observation: i64,
    action: i64,
    window: i64,
) -> Vec<Product> {
    let batch = config.batch_size as i64;
    let (critics, target_critics) = (config.critics, config.target_critics);
    let actor = mlp(observation, &config.hidden, action, 2);
    let forward = Pass::Forward;
    let data_backward = Pass::Backward {
        weights: true,
        first_input: false,
    };
    let mut all = Vec::new();
    match config.algorithm {
        Algorithm::Sac => {
            let q = mlp(observation + action, &config.hidden, 1, 1);
            // The target: a′ ~ π(·|s′), then M target critics.
            repeat(1, batch, &actor, forward, &mut all);
            repeat(target_critics, batch, &q, forward, &mut all);
            // The critics' loss and its gradients.
            repeat(critics, batch, &q, forward, &mut all);
            repeat(critics, batch, &q, data_backward, &mut all);
            // The actor's loss through every critic: their input gradients (the action), the
            // actor's weight and input gradients.
            repeat(1, batch, &actor, forward, &mut all);
            repeat(critics, batch, &q, forward, &mut all);
            let through = Pass::Backward {
                weights: false,
                first_input: true,
            };
            repeat(critics, batch, &q, through, &mut all);
            repeat(1, batch, &actor, data_backward, &mut all);
        }
        Algorithm::Rtac | Algorithm::Dcac => {
            let v = mlp(observation, &config.hidden, 1, 1);
            // Resampling: a*ᵢ ~ π(·|x*ᵢ) for i = 0 … K−1.
            repeat(window as usize, batch, &actor, forward, &mut all);
            // The target, bootstrapped from each row's x*ₙ.
            repeat(target_critics, batch, &v, forward, &mut all);
            // The critics' loss on x₀ and its gradients.
            repeat(critics, batch, &v, forward, &mut all);
            repeat(critics, batch, &v, data_backward, &mut all);
            // The actor's loss: the live critics at x*ₙ, their input gradients, and the
            // actor's K samples (from x*₁ on, their inputs hold resampled actions).
            repeat(critics, batch, &v, forward, &mut all);
            let through = Pass::Backward {
                weights: false,
                first_input: true,
            };
            repeat(critics, batch, &v, through, &mut all);
            repeat(1, batch, &actor, data_backward, &mut all);
            let resampled = Pass::Backward {
                weights: true,
                first_input: true,
            };
            repeat(window as usize - 1, batch, &actor, resampled, &mut all);
        }
    }
    all
}

/// Seconds the `products` take, run one after another on `device` in their layouts (the mean
/// of `rounds` after a warm-up round).
pub fn time_products(products: &[Product], device: Device, rounds: usize) -> f64 {
    let options = (Kind::Float, device);
    let operands: Vec<(Tensor, Tensor)> = products
        .iter()
        .map(|p| match p.transposed {
            Transposed::Neither => (
                Tensor::randn([p.m, p.k], options),
                Tensor::randn([p.k, p.n], options),
            ),
            Transposed::Left => (
                Tensor::randn([p.k, p.m], options).tr(),
                Tensor::randn([p.k, p.n], options),
            ),
            Transposed::Right => (
                Tensor::randn([p.m, p.k], options),
                Tensor::randn([p.n, p.k], options).tr(),
            ),
        })
        .collect();
    let round = || {
        for (a, b) in &operands {
            let _ = a.matmul(b);
        }
        if let Device::Cuda(index) = device {
            tch::Cuda::synchronize(index as i64);
        }
    };
    round();
    let started = Instant::now();
    for _ in 0..rounds {
        round();
    }
    started.elapsed().as_secs_f64() / rounds as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sac_update_of_256_wide_networks_makes_the_products_counted_by_hand() {
        let config = LearnerConfig::default();
        let all = update_products(&config, 83, 3, 1);
        // Target: actor 4 + 2 critics × 3. Critics: 2 × (3 forward + 3 weight + 2 input
        // gradients). Actor: 4 forward + 2 × (3 forward + 3 input gradients) + 4 weight + 3
        // input gradients.
        assert_eq!(all.len(), 10 + 16 + 23);
        assert_eq!(
            all[0],
            Product {
                m: 256,
                k: 83,
                n: 256,
                transposed: Transposed::Right,
            }
        );
        let made_as = |layout| all.iter().filter(|p| p.transposed == layout).count();
        // 26 forward products, 10 weight gradients, 13 input gradients.
        assert_eq!(made_as(Transposed::Right), 10 + 6 + 4 + 6);
        assert_eq!(made_as(Transposed::Left), 6 + 4);
        assert_eq!(made_as(Transposed::Neither), 4 + 6 + 3);
        let megaflops = all.iter().map(Product::flops).sum::<f64>() / 1e6;
        assert!((megaflops - 686.9).abs() < 0.1, "{megaflops} MFLOP");
    }
}
