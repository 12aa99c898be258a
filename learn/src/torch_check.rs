//! Proof that libtorch links, runs and learns here: a small MLP fitted with Adam on a seeded
//! regression task. Used by `rtrl doctor` and the test suite.

use std::sync::Mutex;

use tch::nn::{self, Module, OptimizerConfig};
use tch::{Device, Kind, Tensor};

/// What one fit did.
#[derive(Clone, Debug, serde::Serialize)]
pub struct FitReport {
    pub device: String,
    pub cuda_available: bool,
    pub steps: usize,
    pub initial_loss: f64,
    pub final_loss: f64,
}

impl FitReport {
    /// How many times smaller the loss became.
    pub fn loss_reduction(&self) -> f64 {
        self.initial_loss / self.final_loss.max(f64::MIN_POSITIVE)
    }
}

/// Fits `y = sin(3x₁) + x₂²` on 512 seeded points in [-1, 1]² with a 2-64-64-1 tanh MLP and
/// Adam (lr 3e-3) for `steps` full-batch steps; returns the mean squared error before and after.
pub fn fit_regression(device: Device, seed: i64, steps: usize) -> FitReport {
    // libtorch's generator is process-wide: hold it for the whole fit so that concurrent
    // callers (parallel tests) cannot interleave their draws.
    static TORCH_GENERATOR: Mutex<()> = Mutex::new(());
    let _generator = TORCH_GENERATOR
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    tch::manual_seed(seed);
    let x = Tensor::rand([512, 2], (Kind::Float, device)) * 2.0 - 1.0;
    let target = (x.select(1, 0) * 3.0).sin() + x.select(1, 1).square();
    let target = target.unsqueeze(1);

    let vs = nn::VarStore::new(device);
    let root = vs.root();
    let mlp = nn::seq()
        .add(nn::linear(&root / "l1", 2, 64, Default::default()))
        .add_fn(|t| t.tanh())
        .add(nn::linear(&root / "l2", 64, 64, Default::default()))
        .add_fn(|t| t.tanh())
        .add(nn::linear(&root / "l3", 64, 1, Default::default()));
    let mut adam = nn::Adam::default()
        .build(&vs, 3e-3)
        .expect("Adam over a fresh VarStore");

    let mse = |mlp: &nn::Sequential| mlp.forward(&x).mse_loss(&target, tch::Reduction::Mean);
    let initial_loss = tch::no_grad(|| mse(&mlp)).double_value(&[]);
    for _ in 0..steps {
        adam.backward_step(&mse(&mlp));
    }
    let final_loss = tch::no_grad(|| mse(&mlp)).double_value(&[]);
    FitReport {
        device: format!("{device:?}"),
        cuda_available: tch::Cuda::is_available(),
        steps,
        initial_loss,
        final_loss,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mlp_learns_the_seeded_regression_on_cpu() {
        let report = fit_regression(Device::Cpu, 7, 600);
        println!(
            "libtorch fit on {}: loss {:.4} → {:.6} ({:.0}× smaller); CUDA available: {}",
            report.device,
            report.initial_loss,
            report.final_loss,
            report.loss_reduction(),
            report.cuda_available
        );
        assert!(
            report.loss_reduction() > 50.0,
            "loss fell only {:.1}× ({report:?})",
            report.loss_reduction()
        );
    }

    #[test]
    fn same_seed_same_fit_on_cpu() {
        let a = fit_regression(Device::Cpu, 11, 50);
        let b = fit_regression(Device::Cpu, 11, 50);
        assert_eq!(a.final_loss.to_bits(), b.final_loss.to_bits());
    }
}
