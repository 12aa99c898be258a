//! Adam (Kingma & Ba 2015) over a variable store, with its moments in plain tensors so that a
//! checkpoint can save and restore them exactly (tch's optimiser keeps them out of reach).
//!
//! The parameters live in one flat buffer ([`share_one_buffer`]), so that a step is a handful
//! of operations over all of them instead of a handful per tensor.

use crate::checkpoint::StateError;
use std::collections::HashMap;

use tch::{Kind, Tensor, nn};

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const EPSILON: f64 = 1e-8;

pub struct Adam {
    learning_rate: f64,
    /// Gradients above this global L2 norm are scaled down to it.
    max_grad_norm: Option<f64>,
    /// The trainable variables, sorted by name: views into `parameters`.
    names: Vec<String>,
    variables: Vec<Tensor>,
    /// θ, m and v, flat.
    parameters: Tensor,
    first_moment: Tensor,
    second_moment: Tensor,
    /// Steps taken, t in the bias corrections.
    steps: i64,
}

/// The variables of `store` in name order (all of them, or the trainable ones).
pub fn sorted_variables(store: &nn::VarStore, trainable_only: bool) -> Vec<(String, Tensor)> {
    let mut named: Vec<(String, Tensor)> = store
        .variables()
        .into_iter()
        .filter(|(_, variable)| !trainable_only || variable.requires_grad())
        .collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named
}

/// Moves `variables` into one flat buffer, each keeping its value and shape as a view of it,
/// and returns the buffer: an in-place operation on it changes them all at once.
pub fn share_one_buffer(variables: &[Tensor]) -> Tensor {
    let Some(first) = variables.first() else {
        return Tensor::empty([0], (Kind::Float, tch::Device::Cpu));
    };
    let flat = tch::no_grad(|| {
        Tensor::cat(
            &variables
                .iter()
                .map(|v| v.detach().reshape([-1]))
                .collect::<Vec<_>>(),
            0,
        )
    });
    let mut offset = 0;
    for variable in variables {
        let numel = variable.numel() as i64;
        let view = flat
            .narrow(0, offset, numel)
            .view(variable.size().as_slice());
        variable.shallow_clone().set_data(&view);
        offset += numel;
    }
    assert_eq!(first.kind(), flat.kind(), "variables of one kind");
    flat
}

impl Adam {
    /// Optimises every trainable variable of `store` (moving them into one buffer).
    pub fn new(store: &nn::VarStore, learning_rate: f64, max_grad_norm: Option<f64>) -> Self {
        let (names, variables): (Vec<String>, Vec<Tensor>) =
            sorted_variables(store, true).into_iter().unzip();
        let parameters = share_one_buffer(&variables);
        Self {
            learning_rate,
            max_grad_norm,
            first_moment: parameters.zeros_like(),
            second_moment: parameters.zeros_like(),
            names,
            variables,
            parameters,
            steps: 0,
        }
    }

    /// Steps taken so far (restored with a checkpoint).
    pub fn steps(&self) -> u64 {
        self.steps as u64
    }

    /// The parameters, flat, in name order.
    pub fn parameters(&self) -> &Tensor {
        &self.parameters
    }

    /// Where each variable lies in [`Adam::parameters`]: its name → (offset, length).
    pub fn layout(&self) -> HashMap<String, (usize, usize)> {
        let mut offset = 0;
        self.names
            .iter()
            .zip(&self.variables)
            .map(|(name, variable)| {
                let length = variable.numel();
                offset += length;
                (name.clone(), (offset - length, length))
            })
            .collect()
    }

    /// Gradients of `loss` for this optimiser's parameters alone, then one Adam step. Only
    /// these gradients are computed: the actor's loss runs through the critics, and their
    /// weight gradients, which nothing uses, are never formed.
    pub fn backward_step(&mut self, loss: &Tensor) {
        let gradients = self.gradients(loss);
        self.step(gradients);
    }

    /// ∇_θ loss for this optimiser's parameters θ alone, flat. A parameter the loss does not
    /// reach has gradient 0.
    pub fn gradients(&self, loss: &Tensor) -> Tensor {
        let parameters: Vec<&Tensor> = self.variables.iter().collect();
        let gradients = Tensor::run_backward(&[loss], &parameters, false, false);
        let flat: Vec<Tensor> = gradients
            .iter()
            .zip(&self.variables)
            .map(|(gradient, variable)| {
                if gradient.defined() {
                    gradient.reshape([-1])
                } else {
                    variable.zeros_like().reshape([-1])
                }
            })
            .collect();
        Tensor::cat(&flat, 0)
    }

    /// One Adam step along the flat `gradient` (from [`Adam::gradients`]), clipped to the
    /// global norm first where the optimiser has one.
    pub fn step(&mut self, gradient: Tensor) {
        match self.max_grad_norm {
            Some(max_norm) => self.adam_step(&clip_by_norm(gradient, max_norm)),
            None => self.adam_step(&gradient),
        }
    }

    /// m ← β₁m + (1−β₁)g;  v ← β₂v + (1−β₂)g²;
    /// θ ← θ − lr · (m / (1−β₁ᵗ)) / (√(v / (1−β₂ᵗ)) + ε)   (Algorithm 1)
    fn adam_step(&mut self, gradient: &Tensor) {
        self.steps += 1;
        let t = self.steps as i32;
        let first_correction = 1.0 - BETA1.powi(t);
        let second_correction_sqrt = (1.0 - BETA2.powi(t)).sqrt();
        let step_size = self.learning_rate / first_correction;
        tch::no_grad(|| {
            // βm + (1−β)g is lerp(m, g, 1−β).
            let _ = self.first_moment.lerp_(gradient, 1.0 - BETA1);
            let _ = self.second_moment.lerp_(&gradient.square(), 1.0 - BETA2);
            // θ += m / d with d = −(√v/√(1−β₂ᵗ) + ε)/step_size, formed in place.
            let mut denominator = self.second_moment.sqrt();
            let _ = denominator
                .g_mul_scalar_(-1.0 / (second_correction_sqrt * step_size))
                .g_add_scalar_(-EPSILON / step_size);
            let _ = self.parameters.addcdiv_(&self.first_moment, &denominator);
        });
    }

    /// `flat` cut into the shapes of the variables, named after them.
    fn unflattened<'a>(&'a self, flat: &'a Tensor) -> impl Iterator<Item = (&'a str, Tensor)> {
        let mut offset = 0;
        self.names
            .iter()
            .zip(&self.variables)
            .map(move |(name, variable)| {
                let numel = variable.numel() as i64;
                let view = flat
                    .narrow(0, offset, numel)
                    .view(variable.size().as_slice());
                offset += numel;
                (name.as_str(), view)
            })
    }

    /// The moments and the step count, named after the parameters (for checkpoints).
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut state = vec![(format!("{prefix}steps"), Tensor::from(self.steps))];
        let first = self.unflattened(&self.first_moment);
        let second = self.unflattened(&self.second_moment);
        for ((name, first), (_, second)) in first.zip(second) {
            state.push((format!("{prefix}m.{name}"), first));
            state.push((format!("{prefix}v.{name}"), second));
        }
        state
    }

    /// Restores what [`Adam::state`] saved; the name of the first tensor missing otherwise.
    pub fn load_state(
        &mut self,
        prefix: &str,
        saved: &HashMap<String, Tensor>,
    ) -> Result<(), StateError> {
        let fetch = |name: String| saved.get(&name).ok_or(name);
        let steps = fetch(format!("{prefix}steps"))?;
        for (moment, letter) in [(&self.first_moment, "m"), (&self.second_moment, "v")] {
            for (name, mut slot) in self.unflattened(moment) {
                let value = fetch(format!("{prefix}{letter}.{name}"))?;
                if value.size() != slot.size() {
                    return Err(StateError(format!(
                        "{prefix}{name} (shape {:?})",
                        value.size()
                    )));
                }
                tch::no_grad(|| slot.copy_(value));
            }
        }
        self.steps = steps.int64_value(&[]);
        Ok(())
    }
}

/// g ← g · min(1, c / ‖g‖₂) with ‖g‖₂ the norm of all gradients together, flat in `gradient`
/// (Pascanu et al. 2013), computed on the device without a synchronisation.
fn clip_by_norm(gradient: Tensor, max_norm: f64) -> Tensor {
    tch::no_grad(|| {
        let norm = gradient.square().sum(Kind::Float).sqrt();
        let scale = ((norm + 1e-6).reciprocal() * max_norm).clamp_max(1.0);
        gradient * scale
    })
}

#[cfg(test)]
mod tests {
    use tch::nn::OptimizerConfig;
    use tch::{Device, Kind};

    use super::*;

    /// The same steps as libtorch's own Adam, to float precision. (No random draws: lib tests
    /// run in parallel threads and share libtorch's generator.)
    #[test]
    fn matches_libtorch_adam() {
        let start = Tensor::linspace(-1.0, 1.5, 6, (Kind::Float, Device::Cpu)).view([3, 2]);
        let problem = || {
            let store = nn::VarStore::new(Device::Cpu);
            let weights = store.root().var("w", &[3, 2], nn::Init::Const(0.0));
            // A bias, so that the flat buffer holds two variables.
            let bias = store.root().var("b", &[2], nn::Init::Const(0.5));
            tch::no_grad(|| weights.shallow_clone().copy_(&start));
            (store, (weights, bias))
        };
        let inputs = Tensor::linspace(-2.0, 2.0, 48, (Kind::Float, Device::Cpu)).view([16, 3]);
        let loss =
            |(w, b): &(Tensor, Tensor)| (inputs.matmul(w) + b).sin().square().mean(Kind::Float);
        let (ours_store, ours_w) = problem();
        let (reference_store, reference_w) = problem();
        let mut ours = Adam::new(&ours_store, 0.01, None);
        let mut reference = nn::Adam::default().build(&reference_store, 0.01).unwrap();
        for _ in 0..50 {
            ours.backward_step(&loss(&ours_w));
            reference.backward_step(&loss(&reference_w));
        }
        let moved = (&ours_w.0 - &start).abs().max().double_value(&[]);
        let gap = (&ours_w.0 - &reference_w.0).abs().max().double_value(&[])
            + (&ours_w.1 - &reference_w.1).abs().max().double_value(&[]);
        assert!(moved > 0.1, "50 steps of 0.01 move the weights ({moved})");
        assert!(gap < 1e-6, "weights differ by {gap}");
    }

    #[test]
    fn state_round_trips() {
        let store = nn::VarStore::new(Device::Cpu);
        let w = store.root().var("w", &[4], nn::Init::Const(1.0));
        let mut adam = Adam::new(&store, 0.1, None);
        adam.backward_step(&w.square().sum(Kind::Float));
        let saved: HashMap<String, Tensor> = adam.state("adam.").into_iter().collect();
        let mut fresh = Adam::new(&store, 0.1, None);
        fresh.load_state("adam.", &saved).unwrap();
        assert_eq!(fresh.steps, 1);
        assert_eq!(
            Vec::<f32>::try_from(&fresh.second_moment).unwrap(),
            Vec::<f32>::try_from(&adam.second_moment).unwrap()
        );
        assert!(fresh.load_state("other.", &saved).is_err());
    }

    #[test]
    fn gradients_above_the_norm_are_scaled_to_it_and_the_others_kept() {
        // ‖(3, 4, 0)‖ = 5.
        let gradient = || Tensor::from_slice(&[3.0f32, 4.0, 0.0]);
        let clipped = Vec::<f32>::try_from(clip_by_norm(gradient(), 1.0)).unwrap();
        assert!((clipped[0] - 0.6).abs() < 1e-5 && (clipped[1] - 0.8).abs() < 1e-5);
        assert_eq!(clipped[2], 0.0);
        let kept = Vec::<f32>::try_from(clip_by_norm(gradient(), 10.0)).unwrap();
        assert_eq!(kept, [3.0, 4.0, 0.0]);
    }

    #[test]
    fn variables_in_one_buffer_keep_their_values_and_follow_it() {
        let store = nn::VarStore::new(Device::Cpu);
        let a = store.root().var("a", &[2, 2], nn::Init::Const(1.0));
        let b = store.root().var("b", &[3], nn::Init::Const(2.0));
        let (_, variables): (Vec<String>, Vec<Tensor>) =
            sorted_variables(&store, true).into_iter().unzip();
        let mut flat = share_one_buffer(&variables);
        assert_eq!(
            Vec::<f32>::try_from(&flat).unwrap(),
            [1.0, 1.0, 1.0, 1.0, 2.0, 2.0, 2.0]
        );
        assert_eq!((a.size(), b.size()), (vec![2, 2], vec![3]));
        let _ = tch::no_grad(|| flat.g_mul_scalar_(3.0));
        assert_eq!(Vec::<f32>::try_from(a.reshape([-1])).unwrap(), [3.0; 4]);
        assert_eq!(Vec::<f32>::try_from(&b).unwrap(), [6.0; 3]);
        // Still leaves with gradients of their own.
        let gradients =
            Tensor::run_backward(&[(&a.sum(Kind::Float) * 2.0)], &[&a, &b], false, true);
        assert_eq!(
            Vec::<f32>::try_from(gradients[0].reshape([-1])).unwrap(),
            [2.0; 4]
        );
        assert!(!gradients[1].defined());
    }
}
