//! What SAC, RTAC and DCAC share: their config, the `Learner` interface the training loop
//! drives, and the parts every one of them has — a tanh-Gaussian actor, twin critics with
//! Polyak-averaged targets (a pair, or REDQ's ensemble), an entropy coefficient, their Adam
//! optimisers and checkpoint state.

use std::collections::HashMap;

use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use tch::{Device, Kind, Tensor, nn};

use super::adam::{Adam, share_one_buffer, sorted_variables};
use super::memory::ReplayMemory;
use super::model::Actor;
use super::phases::PhaseClock;
use crate::checkpoint::StateError;
use crate::config::{Architecture, LearnerConfig};
use env::Observation;

/// Why a learner cannot be built.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

/// What one update did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct UpdateReport {
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub alpha: f64,
    /// −E[log π(a|x)] of the batch.
    pub entropy: f64,
}

/// What the training loop needs of an algorithm.
pub trait Learner {
    fn config(&self) -> &LearnerConfig;
    /// Steps the memory must hold before the first update.
    fn min_memory(&self) -> usize;
    /// One update from a batch it samples from `memory`.
    fn update(&mut self, memory: &ReplayMemory, rng: &mut ChaCha8Rng) -> UpdateReport {
        self.update_timed(memory, rng, &mut PhaseClock::off())
    }
    /// [`Learner::update`], its phases timed on `clock`.
    fn update_timed(
        &mut self,
        memory: &ReplayMemory,
        rng: &mut ChaCha8Rng,
        clock: &mut PhaseClock,
    ) -> UpdateReport;
    /// Its actor, critics, targets and α.
    fn networks(&self) -> &dyn NetworkState;
    fn networks_mut(&mut self) -> &mut dyn NetworkState;

    /// The action for one observation: sampled while exploring, the mode when evaluating.
    fn act(&self, observation: &Observation, deterministic: bool) -> Vec<f32> {
        self.networks().act(observation, deterministic)
    }
    /// tanh(μ + σε) for a given standard-normal ε: exploring with noise correlated in time.
    fn act_with_noise(&self, observation: &Observation, noise: &[f32]) -> Vec<f32> {
        self.networks().act_with_noise(observation, noise)
    }
    /// Every network, target, α and optimiser moment, named: what a checkpoint saves.
    fn state(&self) -> Vec<(String, Tensor)> {
        self.networks().state()
    }
    /// Restores [`Learner::state`]; names the first tensor that is missing or of another shape.
    fn load_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), StateError> {
        self.networks_mut().load_state(saved)
    }
    /// The actor's weights alone: what `rtrl run` needs.
    fn policy_state(&self) -> Vec<(String, Tensor)> {
        self.networks().policy_state()
    }
}

/// What every learner's [`Networks`] offer, whatever their critics.
pub trait NetworkState {
    fn act(&self, observation: &Observation, deterministic: bool) -> Vec<f32>;
    fn act_with_noise(&self, observation: &Observation, noise: &[f32]) -> Vec<f32>;
    fn state(&self) -> Vec<(String, Tensor)>;
    fn load_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), StateError>;
    fn policy_state(&self) -> Vec<(String, Tensor)>;
    /// The critic updates made by the run's first finished lap, where the targets' anneal
    /// counts from (`[learner] tau_anneal_from = "first-lap"`).
    fn set_first_lap(&mut self, updates: Option<u64>);
}

/// The entropy coefficient α = exp(log α), fixed or tuned (SAC, eq. 18).
pub struct Entropy {
    store: nn::VarStore,
    log_alpha: Tensor,
    optimizer: Adam,
    /// The entropy H̄ a learned α aims for; none when α is fixed.
    target: Option<f64>,
}

impl Entropy {
    fn new(config: &LearnerConfig, action_dim: usize, device: Device) -> Self {
        let store = nn::VarStore::new(device);
        let log_alpha = store
            .root()
            .var("log_alpha", &[1], nn::Init::Const(config.alpha.ln()));
        Self {
            optimizer: Adam::new(&store, config.learning_rate, None),
            target: config
                .learn_alpha
                .then(|| config.target_entropy.unwrap_or(-(action_dim as f64))),
            store,
            log_alpha,
        }
    }

    /// α, outside the graph.
    pub fn alpha(&self) -> Tensor {
        self.log_alpha.detach().exp()
    }

    /// J(α) = E[−α (log π(ã|x) + H̄)], a step on log α   (SAC, eq. 18)
    pub fn update(&mut self, log_prob: &Tensor) {
        if let Some(target) = self.target {
            let loss = -(&self.log_alpha * (log_prob.detach() + target)).mean(Kind::Float);
            self.optimizer.backward_step(&loss);
        }
    }
}

/// minᵢ of the critics' estimates.
pub fn minimum(estimates: Vec<Tensor>) -> Tensor {
    estimates
        .into_iter()
        .reduce(|low, estimate| low.minimum(&estimate))
        .expect("at least one critic")
}

/// Σⱼ of the critics' regression losses against one target.
pub fn ensemble_loss(
    predictions: impl Iterator<Item = Tensor>,
    target: &Tensor,
    huber_delta: f64,
) -> Tensor {
    predictions
        .map(|prediction| critic_loss(&prediction, target, huber_delta))
        .reduce(|sum, loss| sum + loss)
        .expect("at least one critic")
}

/// A critic's regression loss: E[Huber_δ(prediction − target)] (½ E[(prediction − target)²]
/// within δ, linear beyond), or ½ E[(prediction − target)²] for δ = ∞.
pub fn critic_loss(prediction: &Tensor, target: &Tensor, huber_delta: f64) -> Tensor {
    if huber_delta.is_finite() {
        prediction.huber_loss(target, tch::Reduction::Mean, huber_delta)
    } else {
        0.5 * (prediction - target).square().mean(Kind::Float)
    }
}

/// An actor, N critics of type `C` with their targets, and α, with their optimisers.
pub struct Networks<C> {
    pub device: Device,
    actor_store: nn::VarStore,
    pub actor: Actor,
    pub actor_optimizer: Adam,
    critic_store: nn::VarStore,
    pub critics: Vec<C>,
    pub critic_optimizer: Adam,
    target_store: nn::VarStore,
    pub targets: Vec<C>,
    /// The targets' variables, flat, in the order of the critic optimiser's.
    target_parameters: Tensor,
    /// M: how many target critics each target takes its minimum over.
    target_critics: usize,
    pub entropy: Entropy,
    /// The critic updates made by the run's first finished lap (none yet: `None`).
    first_lap: Option<u64>,
}

impl<C> Networks<C> {
    /// `critic(path)` builds one critic under `path`.
    pub fn new(
        architecture: &Architecture,
        action_dim: usize,
        config: &LearnerConfig,
        device: Device,
        critic: impl Fn(&nn::Path) -> C,
    ) -> Result<Self, tch::TchError> {
        let actor_store = nn::VarStore::new(device);
        let actor = Actor::new(
            &(actor_store.root() / "actor"),
            architecture,
            action_dim as i64,
        );
        let ensemble = |store: &nn::VarStore| {
            let root = store.root() / "critic";
            (1..=config.critics)
                .map(|i| critic(&(&root / format!("q{i}"))))
                .collect::<Vec<_>>()
        };
        let critic_store = nn::VarStore::new(device);
        let critics = ensemble(&critic_store);
        let mut target_store = nn::VarStore::new(device);
        let targets = ensemble(&target_store);
        target_store.copy(&critic_store)?;
        target_store.freeze();
        let critic_optimizer = Adam::new(&critic_store, config.learning_rate, config.max_grad_norm);
        // The targets in one buffer, in the critics' order: θ̄ and θ side by side.
        let (_, target_variables): (Vec<String>, Vec<Tensor>) =
            sorted_variables(&target_store, false).into_iter().unzip();
        let target_parameters = share_one_buffer(&target_variables);
        assert_eq!(
            target_parameters.size(),
            critic_optimizer.parameters().size(),
            "every critic variable is trained"
        );
        Ok(Self {
            device,
            actor_optimizer: Adam::new(
                &actor_store,
                config.actor_step_size(),
                config.max_grad_norm,
            ),
            critic_optimizer,
            target_parameters,
            entropy: Entropy::new(config, action_dim, device),
            actor_store,
            actor,
            critic_store,
            critics,
            target_store,
            targets,
            target_critics: config.target_critics,
            first_lap: None,
        })
    }

    /// The target critics the next target takes its minimum over: all of them, or REDQ's
    /// random subset M of the N, drawn anew each update (Chen et al. 2021, Alg. 1 line 5).
    pub fn target_subset(&self, rng: &mut ChaCha8Rng) -> Vec<&C> {
        self.target_indices(rng)
            .into_iter()
            .map(|i| &self.targets[i])
            .collect()
    }

    /// [`Networks::target_subset`] as indices into the ensemble.
    pub fn target_indices(&self, rng: &mut ChaCha8Rng) -> Vec<usize> {
        let ensemble = self.targets.len();
        if self.target_critics == ensemble {
            return (0..ensemble).collect();
        }
        rand::seq::index::sample(rng, ensemble, self.target_critics).into_vec()
    }

    /// The targets' variables, flat, laid out as the critic optimiser's parameters.
    pub fn target_parameters(&self) -> &Tensor {
        &self.target_parameters
    }

    /// The critics' estimate the actor climbs: their minimum where every target takes all of
    /// them (SAC's clipped double Q), the ensemble's mean where targets take a random subset
    /// (REDQ, Alg. 1 line 10: (1/N) Σᵢ Q_φᵢ).
    pub fn actor_estimate(&self, estimates: Vec<Tensor>) -> Tensor {
        if self.actor_climbs_the_minimum() {
            minimum(estimates)
        } else {
            Tensor::stack(&estimates, 0).mean_dim(0, false, Kind::Float)
        }
    }

    /// Whether [`Networks::actor_estimate`] is the critics' minimum (SAC) rather than their
    /// mean (REDQ).
    pub fn actor_climbs_the_minimum(&self) -> bool {
        self.target_critics == self.critics.len()
    }

    /// θ̄ ← τθ + (1 − τ)θ̄, with τ after the critic updates made so far and by the first
    /// lap ([`LearnerConfig::target_rate`]).
    pub fn polyak(&mut self, config: &LearnerConfig) {
        let tau = config.target_rate(self.critic_optimizer.steps(), self.first_lap);
        tch::no_grad(|| {
            let _ = self
                .target_parameters
                .lerp_(self.critic_optimizer.parameters(), tau);
        });
    }

    fn stores(&self) -> [(&'static str, &nn::VarStore); 4] {
        [
            ("actor", &self.actor_store),
            ("critic", &self.critic_store),
            ("target", &self.target_store),
            ("alpha", &self.entropy.store),
        ]
    }

    fn optimizers_mut(&mut self) -> [(&'static str, &mut Adam); 3] {
        [
            ("actor", &mut self.actor_optimizer),
            ("critic", &mut self.critic_optimizer),
            ("alpha", &mut self.entropy.optimizer),
        ]
    }
}

impl<C> NetworkState for Networks<C> {
    fn set_first_lap(&mut self, updates: Option<u64>) {
        self.first_lap = updates;
    }

    fn act(&self, observation: &Observation, deterministic: bool) -> Vec<f32> {
        self.actor.act(observation, deterministic, self.device)
    }

    fn act_with_noise(&self, observation: &Observation, noise: &[f32]) -> Vec<f32> {
        self.actor.act_with_noise(observation, noise, self.device)
    }

    fn state(&self) -> Vec<(String, Tensor)> {
        let mut state = Vec::new();
        for (prefix, store) in self.stores() {
            for (name, tensor) in store.variables() {
                state.push((format!("{prefix}.{name}"), tensor));
            }
        }
        for (prefix, optimizer) in [
            ("actor", &self.actor_optimizer),
            ("critic", &self.critic_optimizer),
            ("alpha", &self.entropy.optimizer),
        ] {
            state.extend(optimizer.state(&format!("adam.{prefix}.")));
        }
        state
    }

    fn load_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), StateError> {
        for (prefix, store) in self.stores() {
            load_store(store, &format!("{prefix}."), saved)?;
        }
        for (prefix, optimizer) in self.optimizers_mut() {
            optimizer.load_state(&format!("adam.{prefix}."), saved)?;
        }
        Ok(())
    }

    fn policy_state(&self) -> Vec<(String, Tensor)> {
        self.actor_store.variables().into_iter().collect()
    }
}

/// Copies `saved[prefix + name]` into each variable of `store`; names the first tensor that is
/// missing or of another shape.
pub fn load_store(
    store: &nn::VarStore,
    prefix: &str,
    saved: &HashMap<String, Tensor>,
) -> Result<(), StateError> {
    for (name, mut tensor) in store.variables() {
        let key = format!("{prefix}{name}");
        let value = saved.get(&key).ok_or_else(|| format!("{key} is missing"))?;
        if value.size() != tensor.size() {
            return Err(StateError(format!(
                "{key} has shape {:?}, this network {:?}",
                value.size(),
                tensor.size()
            )));
        }
        tch::no_grad(|| tensor.copy_(value));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::AnnealOrigin;
    use policy::InputShape;
    use rand::SeedableRng;
    use std::cell::Cell;
    use std::collections::BTreeSet;

    /// Networks whose "critics" are their numbers: critics 0 … N−1, targets N … 2N−1.
    fn numbered(critics: usize, target_critics: usize) -> Networks<usize> {
        let config = LearnerConfig {
            hidden: vec![8],
            critics,
            target_critics,
            ..LearnerConfig::default()
        };
        let next = Cell::new(0);
        let architecture = config.architecture(InputShape::floats(3));
        Networks::new(&architecture, 1, &config, Device::Cpu, |_| {
            next.replace(next.get() + 1)
        })
        .unwrap()
    }

    #[test]
    fn redq_targets_take_a_fresh_random_pair_of_the_ensemble_and_a_twin_always_both() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let redq = numbered(10, 2);
        let mut drawn = BTreeSet::new();
        let mut pairs = BTreeSet::new();
        for _ in 0..200 {
            let pair: Vec<usize> = redq.target_subset(&mut rng).into_iter().copied().collect();
            assert_eq!(pair.len(), 2);
            assert_ne!(pair[0], pair[1], "two distinct critics");
            assert!(
                pair.iter().all(|i| (10..20).contains(i)),
                "targets: {pair:?}"
            );
            drawn.extend(pair.iter().copied());
            pairs.insert((pair[0].min(pair[1]), pair[0].max(pair[1])));
        }
        assert_eq!(drawn.len(), 10, "every target critic takes part");
        assert!(pairs.len() > 30, "{} of 45 pairs in 200 draws", pairs.len());
        // A twin's target takes both, and draws nothing: seeded SAC runs stay as they were.
        let twin = numbered(2, 2);
        let before = rng.clone();
        let both: Vec<usize> = twin.target_subset(&mut rng).into_iter().copied().collect();
        assert_eq!(both, [2, 3]);
        assert_eq!(rng, before);
    }

    #[test]
    fn the_actor_steps_at_a_fifth_of_the_critics_rate_or_at_its_own() {
        // Adam's first step moves every parameter by its learning rate (m̂/√v̂ = ±1).
        let first_step = |networks: &mut Networks<Tensor>, actor: bool| {
            let optimizer = if actor {
                &mut networks.actor_optimizer
            } else {
                &mut networks.critic_optimizer
            };
            let before = optimizer.parameters().copy();
            optimizer.step(before.ones_like());
            (&before - optimizer.parameters())
                .abs()
                .mean(None)
                .double_value(&[])
        };
        let networks = |actor_learning_rate| {
            let config = LearnerConfig {
                hidden: vec![8],
                learning_rate: 1e-3,
                actor_learning_rate,
                ..LearnerConfig::default()
            };
            let architecture = config.architecture(InputShape::floats(3));
            Networks::new(&architecture, 1, &config, Device::Cpu, |path| {
                path.var("weight", &[4], nn::Init::Const(1.0))
            })
            .unwrap()
        };
        // Within 5 %: f32 parameters near 1 round each step by up to 6e-8.
        let close =
            |step: f64, learning_rate: f64| (step - learning_rate).abs() < 0.05 * learning_rate;
        let mut by_default = networks(None);
        let actor_step = first_step(&mut by_default, true);
        assert!(close(actor_step, 2e-4), "the actor stepped {actor_step:e}");
        assert!(close(first_step(&mut by_default, false), 1e-3));
        let mut two_rates = networks(Some(1e-5));
        let actor_step = first_step(&mut two_rates, true);
        assert!(close(actor_step, 1e-5), "the actor stepped {actor_step:e}");
        assert!(close(first_step(&mut two_rates, false), 1e-3));
    }

    /// Networks whose critics are one 4-weight variable of ones, with τ = 0 until one
    /// critic update past `origin`'s start, 0.5 from then on.
    fn one_variable_networks(origin: AnnealOrigin) -> (LearnerConfig, Networks<Tensor>) {
        let config = LearnerConfig {
            hidden: vec![8],
            learning_rate: 0.1,
            tau: 0.0,
            tau_final: Some(0.5),
            tau_anneal_updates: [1, 1],
            tau_anneal_from: origin,
            ..LearnerConfig::default()
        };
        let architecture = config.architecture(InputShape::floats(3));
        let networks = Networks::new(&architecture, 1, &config, Device::Cpu, |path| {
            path.var("weight", &[4], nn::Init::Const(1.0))
        })
        .unwrap();
        (config, networks)
    }

    fn mean(t: &Tensor) -> f64 {
        t.mean(None).double_value(&[])
    }

    /// A critic step of gradient 1, then the targets' Polyak step; the targets' mean after.
    fn critic_step_and_polyak(networks: &mut Networks<Tensor>, config: &LearnerConfig) -> f64 {
        let gradient = networks.critic_optimizer.parameters().ones_like();
        networks.critic_optimizer.step(gradient);
        networks.polyak(config);
        mean(networks.target_parameters())
    }

    #[test]
    fn the_targets_follow_at_the_rate_the_critic_updates_so_far_give() {
        let (config, mut networks) = one_variable_networks(AnnealOrigin::Start);
        let target = critic_step_and_polyak(&mut networks, &config);
        // Adam's first step: θ = 1 − 0.1 (m̂/√v̂ = 1); τ = 0.5 after it: θ̄ = (1 + 0.9)/2.
        let critic = mean(networks.critic_optimizer.parameters());
        assert!((critic - 0.9).abs() < 1e-6, "{critic}");
        assert!(
            (target - 0.95).abs() < 1e-6,
            "τ = 0.5 after one update: θ̄ = {target}"
        );
    }

    #[test]
    fn counted_from_the_first_lap_the_targets_hold_until_it_and_then_follow() {
        let (config, mut networks) = one_variable_networks(AnnealOrigin::FirstLap);
        for _ in 0..3 {
            let target = critic_step_and_polyak(&mut networks, &config);
            assert_eq!(target, 1.0, "no lap: τ = 0");
        }
        networks.set_first_lap(Some(3));
        let target = critic_step_and_polyak(&mut networks, &config);
        let critic = mean(networks.critic_optimizer.parameters());
        assert!(
            critic < 1.0 && (target - (1.0 + critic) / 2.0).abs() < 1e-6,
            "an update after the lap: τ = 0.5, θ = {critic}, θ̄ = {target}"
        );
    }

    #[test]
    fn the_actor_climbs_a_twins_minimum_and_an_ensembles_mean() {
        let estimates = || {
            vec![
                Tensor::from_slice(&[1.0f32, 6.0]),
                Tensor::from_slice(&[3.0f32, 2.0]),
                Tensor::from_slice(&[5.0f32, 1.0]),
            ]
        };
        let values = |networks: Networks<usize>| {
            Vec::<f32>::try_from(networks.actor_estimate(estimates())).unwrap()
        };
        assert_eq!(values(numbered(3, 3)), [1.0, 1.0]);
        assert_eq!(values(numbered(3, 2)), [3.0, 3.0]);
    }

    #[test]
    fn the_huber_critic_loss_is_the_squared_one_within_delta_and_linear_beyond() {
        let prediction = Tensor::from_slice(&[0.0f32, 0.0]);
        let loss = |target: [f32; 2], delta| {
            critic_loss(&prediction, &Tensor::from_slice(&target), delta).double_value(&[])
        };
        // Errors 0.5 and 2: ½(0.25 + 4)/2 squared; within δ = 1 only the first is quadratic.
        assert!((loss([0.5, 2.0], f64::INFINITY) - 1.0625).abs() < 1e-6);
        assert!((loss([0.5, 2.0], 1.0) - (0.125 + 1.5) / 2.0).abs() < 1e-6);
        // A finish bonus's error of 465 costs 465 − ½, not 108,112.
        assert!((loss([465.0, 0.0], 1.0) - 464.5 / 2.0).abs() < 1e-3);
        assert_eq!(loss([0.5, 0.25], 1.0), loss([0.5, 0.25], f64::INFINITY));
    }
}
