//! Adam (Kingma & Ba 2015) over a variable store, with its moments in plain tensors so that a
//! checkpoint can save and restore them exactly (tch's optimiser keeps them out of reach).

use crate::checkpoint::StateError;
use std::collections::HashMap;

use tch::{Tensor, nn};

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const EPSILON: f64 = 1e-8;

/// One parameter and its first and second moment estimates.
struct Slot {
    name: String,
    parameter: Tensor,
    first_moment: Tensor,
    second_moment: Tensor,
}

pub struct Adam {
    learning_rate: f64,
    slots: Vec<Slot>,
    /// Steps taken, t in the bias corrections.
    steps: i64,
}

impl Adam {
    /// Optimises every trainable variable of `store`.
    pub fn new(store: &nn::VarStore, learning_rate: f64) -> Self {
        let mut named: Vec<(String, Tensor)> = store.variables().into_iter().collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        let slots = named
            .into_iter()
            .filter(|(_, parameter)| parameter.requires_grad())
            .map(|(name, parameter)| Slot {
                first_moment: parameter.zeros_like(),
                second_moment: parameter.zeros_like(),
                name,
                parameter,
            })
            .collect();
        Self {
            learning_rate,
            slots,
            steps: 0,
        }
    }

    /// Gradients of `loss` for this optimiser's parameters alone, then one Adam step. Only
    /// these gradients are computed: the actor's loss runs through the critics, and their
    /// weight gradients, which nothing uses, are never formed.
    pub fn backward_step(&mut self, loss: &Tensor) {
        let parameters: Vec<&Tensor> = self.slots.iter().map(|slot| &slot.parameter).collect();
        let gradients = Tensor::run_backward(&[loss], &parameters, false, false);
        self.step(&gradients);
    }

    /// m ← β₁m + (1−β₁)g;  v ← β₂v + (1−β₂)g²;
    /// θ ← θ − lr · (m / (1−β₁ᵗ)) / (√(v / (1−β₂ᵗ)) + ε)   (Algorithm 1)
    fn step(&mut self, gradients: &[Tensor]) {
        self.steps += 1;
        let t = self.steps as i32;
        let first_correction = 1.0 - BETA1.powi(t);
        let second_correction_sqrt = (1.0 - BETA2.powi(t)).sqrt();
        let step_size = self.learning_rate / first_correction;
        tch::no_grad(|| {
            for (slot, gradient) in self.slots.iter_mut().zip(gradients) {
                // A parameter the loss does not reach keeps its value.
                if !gradient.defined() {
                    continue;
                }
                let _ = slot.first_moment.lerp_(gradient, 1.0 - BETA1);
                let _ = slot
                    .second_moment
                    .g_mul_scalar_(BETA2)
                    .addcmul_(gradient, &(gradient * (1.0 - BETA2)));
                let denominator = (slot.second_moment.sqrt() / second_correction_sqrt) + EPSILON;
                let _ = slot
                    .parameter
                    .addcdiv_(&(&slot.first_moment * -step_size), &denominator);
            }
        });
    }

    /// The moments and the step count, named after the parameters (for checkpoints).
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut state = vec![(format!("{prefix}steps"), Tensor::from(self.steps))];
        for slot in &self.slots {
            state.push((
                format!("{prefix}m.{}", slot.name),
                slot.first_moment.shallow_clone(),
            ));
            state.push((
                format!("{prefix}v.{}", slot.name),
                slot.second_moment.shallow_clone(),
            ));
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
        for slot in &mut self.slots {
            let first = fetch(format!("{prefix}m.{}", slot.name))?;
            let second = fetch(format!("{prefix}v.{}", slot.name))?;
            for (moment, value) in [
                (&mut slot.first_moment, first),
                (&mut slot.second_moment, second),
            ] {
                if value.size() != moment.size() {
                    return Err(StateError(format!(
                        "{prefix}{} (shape {:?})",
                        slot.name,
                        value.size()
                    )));
                }
                tch::no_grad(|| moment.copy_(value));
            }
        }
        self.steps = steps.int64_value(&[]);
        Ok(())
    }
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
            tch::no_grad(|| weights.shallow_clone().copy_(&start));
            (store, weights)
        };
        let inputs = Tensor::linspace(-2.0, 2.0, 48, (Kind::Float, Device::Cpu)).view([16, 3]);
        let loss = |w: &Tensor| inputs.matmul(w).sin().square().mean(Kind::Float);
        let (ours_store, ours_w) = problem();
        let (reference_store, reference_w) = problem();
        let mut ours = Adam::new(&ours_store, 0.01);
        let mut reference = nn::Adam::default().build(&reference_store, 0.01).unwrap();
        for _ in 0..50 {
            ours.backward_step(&loss(&ours_w));
            reference.backward_step(&loss(&reference_w));
        }
        let moved = (&ours_w - &start).abs().max().double_value(&[]);
        let gap = (&ours_w - &reference_w).abs().max().double_value(&[]);
        assert!(moved > 0.1, "50 steps of 0.01 move the weights ({moved})");
        assert!(gap < 1e-6, "weights differ by {gap}");
    }

    #[test]
    fn state_round_trips() {
        let store = nn::VarStore::new(Device::Cpu);
        let w = store.root().var("w", &[4], nn::Init::Const(1.0));
        let mut adam = Adam::new(&store, 0.1);
        adam.backward_step(&w.square().sum(Kind::Float));
        let saved: HashMap<String, Tensor> = adam.state("adam.").into_iter().collect();
        let mut fresh = Adam::new(&store, 0.1);
        fresh.load_state("adam.", &saved).unwrap();
        assert_eq!(fresh.steps, 1);
        assert_eq!(
            Vec::<f32>::try_from(&fresh.slots[0].second_moment).unwrap(),
            Vec::<f32>::try_from(&adam.slots[0].second_moment).unwrap()
        );
        assert!(fresh.load_state("other.", &saved).is_err());
    }
}
