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
    /// Gradients above this global L2 norm are scaled down to it.
    max_grad_norm: Option<f64>,
    slots: Vec<Slot>,
    /// Steps taken, t in the bias corrections.
    steps: i64,
}

impl Adam {
    /// Optimises every trainable variable of `store`.
    pub fn new(store: &nn::VarStore, learning_rate: f64, max_grad_norm: Option<f64>) -> Self {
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
            max_grad_norm,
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
        match self.max_grad_norm {
            Some(max_norm) => self.step(&clip_by_global_norm(gradients, max_norm)),
            None => self.step(&gradients),
        }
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

/// g ← g · min(1, c / ‖g‖₂) with ‖g‖₂ the norm of all gradients together (Pascanu et al.
/// 2013), computed on the device without a synchronisation.
fn clip_by_global_norm(gradients: Vec<Tensor>, max_norm: f64) -> Vec<Tensor> {
    tch::no_grad(|| {
        let squares: Vec<Tensor> = gradients
            .iter()
            .filter(|g| g.defined())
            .map(|g| g.square().sum(tch::Kind::Float))
            .collect();
        let Some(first) = squares.first() else {
            return gradients;
        };
        let norm = Tensor::stack(&squares, 0).sum(first.kind()).sqrt();
        let scale = ((norm + 1e-6).reciprocal() * max_norm).clamp_max(1.0);
        gradients
            .into_iter()
            .map(|g| if g.defined() { g * &scale } else { g })
            .collect()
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
            tch::no_grad(|| weights.shallow_clone().copy_(&start));
            (store, weights)
        };
        let inputs = Tensor::linspace(-2.0, 2.0, 48, (Kind::Float, Device::Cpu)).view([16, 3]);
        let loss = |w: &Tensor| inputs.matmul(w).sin().square().mean(Kind::Float);
        let (ours_store, ours_w) = problem();
        let (reference_store, reference_w) = problem();
        let mut ours = Adam::new(&ours_store, 0.01, None);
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
        let mut adam = Adam::new(&store, 0.1, None);
        adam.backward_step(&w.square().sum(Kind::Float));
        let saved: HashMap<String, Tensor> = adam.state("adam.").into_iter().collect();
        let mut fresh = Adam::new(&store, 0.1, None);
        fresh.load_state("adam.", &saved).unwrap();
        assert_eq!(fresh.steps, 1);
        assert_eq!(
            Vec::<f32>::try_from(&fresh.slots[0].second_moment).unwrap(),
            Vec::<f32>::try_from(&adam.slots[0].second_moment).unwrap()
        );
        assert!(fresh.load_state("other.", &saved).is_err());
    }

    #[test]
    fn gradients_above_the_norm_are_scaled_to_it_and_the_others_kept() {
        let values = |gradients: Vec<Tensor>| -> Vec<Vec<f32>> {
            gradients
                .iter()
                .map(|g| Vec::<f32>::try_from(g).unwrap())
                .collect()
        };
        // ‖(3, 4, 0)‖ = 5, one gradient undefined (a parameter the loss does not reach).
        let gradients = || {
            vec![
                Tensor::from_slice(&[3.0f32, 4.0]),
                Tensor::new(),
                Tensor::from_slice(&[0.0f32]),
            ]
        };
        let clipped = clip_by_global_norm(gradients(), 1.0);
        assert!(!clipped[1].defined());
        let clipped = values(vec![clipped[0].shallow_clone(), clipped[2].shallow_clone()]);
        assert!((clipped[0][0] - 0.6).abs() < 1e-5 && (clipped[0][1] - 0.8).abs() < 1e-5);
        assert_eq!(clipped[1], [0.0]);
        let kept = clip_by_global_norm(gradients(), 10.0);
        assert_eq!(
            values(vec![kept[0].shallow_clone(), kept[2].shallow_clone()]),
            [vec![3.0, 4.0], vec![0.0]]
        );
    }
}
