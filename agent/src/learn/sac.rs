//! Soft Actor-Critic (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and Applications"):
//! twin Q critics with Polyak-averaged targets, a tanh-Gaussian actor, and a fixed or learned
//! entropy coefficient α.

use std::collections::HashMap;

use serde::{Deserialize, Serialize};
use tch::nn;
use tch::{Device, Kind, Tensor};

use super::adam::Adam;
use super::memory::Batch;
use super::model::{Actor, QCritic};

/// `[sac]` in the config; defaults are the DCAC paper's (DESIGN.md §7) except the entropy
/// coefficient, learned from 0.2 towards the target entropy: the paper's fixed α = 1 suits its
/// MuJoCo rewards, while a racing step earns about 0.15 (0.75 scaled), so a fixed bonus of that
/// size would outweigh driving.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    pub learning_rate: f64,
    /// Discount γ.
    pub gamma: f64,
    /// Polyak rate τ of the target critics.
    pub tau: f64,
    /// Rewards are multiplied by this before learning.
    pub reward_scale: f64,
    /// Entropy coefficient α; with `learn_alpha` its starting value.
    pub alpha: f64,
    /// Tune α to keep the policy's entropy near `target_entropy`.
    pub learn_alpha: bool,
    /// Entropy the learned α aims for (default: −action dimension).
    pub target_entropy: Option<f64>,
    /// Hidden layer widths of every network.
    pub hidden: Vec<i64>,
    pub batch_size: usize,
}

impl SacConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.batch_size == 0 || self.hidden.iter().any(|&width| width <= 0) {
            return Err("[sac] batch_size and every hidden width must be positive".into());
        }
        if !(0.0..=1.0).contains(&self.gamma) || !(0.0..=1.0).contains(&self.tau) {
            return Err(format!(
                "[sac] gamma = {} and tau = {} must lie in [0, 1]",
                self.gamma, self.tau
            ));
        }
        if self.alpha <= 0.0 || self.learning_rate <= 0.0 {
            return Err("[sac] alpha and learning_rate must be positive".into());
        }
        Ok(())
    }
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            learning_rate: 3e-4,
            gamma: 0.99,
            tau: 0.005,
            reward_scale: 5.0,
            alpha: 0.2,
            learn_alpha: true,
            target_entropy: None,
            hidden: vec![256, 256],
            batch_size: 256,
        }
    }
}

/// What one update did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct UpdateReport {
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub alpha: f64,
    /// −E[log π(a|s)] of the batch.
    pub entropy: f64,
}

/// The learner's networks and optimisers.
pub struct Sac {
    config: SacConfig,
    device: Device,
    actor_store: nn::VarStore,
    actor: Actor,
    actor_optimizer: Adam,
    critic_store: nn::VarStore,
    critics: [QCritic; 2],
    critic_optimizer: Adam,
    target_store: nn::VarStore,
    targets: [QCritic; 2],
    alpha_store: nn::VarStore,
    log_alpha: Tensor,
    alpha_optimizer: Adam,
    target_entropy: f64,
}

fn twin(path: &nn::Path, observation: i64, action: i64, hidden: &[i64]) -> [QCritic; 2] {
    [
        QCritic::new(&(path / "q1"), observation, action, hidden),
        QCritic::new(&(path / "q2"), observation, action, hidden),
    ]
}

impl Sac {
    pub fn new(
        observation_dim: usize,
        action_dim: usize,
        config: SacConfig,
        device: Device,
    ) -> Result<Self, tch::TchError> {
        let (o, a) = (observation_dim as i64, action_dim as i64);
        let actor_store = nn::VarStore::new(device);
        let actor = Actor::new(&(actor_store.root() / "actor"), o, &config.hidden, a);
        let critic_store = nn::VarStore::new(device);
        let critics = twin(&(critic_store.root() / "critic"), o, a, &config.hidden);
        let mut target_store = nn::VarStore::new(device);
        let targets = twin(&(target_store.root() / "critic"), o, a, &config.hidden);
        target_store.copy(&critic_store)?;
        target_store.freeze();
        let alpha_store = nn::VarStore::new(device);
        let log_alpha = alpha_store.root().var(
            "log_alpha",
            &[1],
            nn::Init::Const(config.alpha.max(1e-8).ln()),
        );
        Ok(Self {
            actor_optimizer: Adam::new(&actor_store, config.learning_rate),
            critic_optimizer: Adam::new(&critic_store, config.learning_rate),
            alpha_optimizer: Adam::new(&alpha_store, config.learning_rate),
            target_entropy: config.target_entropy.unwrap_or(-(action_dim as f64)),
            config,
            device,
            actor_store,
            actor,
            critic_store,
            critics,
            target_store,
            targets,
            alpha_store,
            log_alpha,
        })
    }

    pub fn device(&self) -> Device {
        self.device
    }

    pub fn config(&self) -> &SacConfig {
        &self.config
    }

    fn alpha(&self) -> Tensor {
        self.log_alpha.detach().exp()
    }

    /// The action for one observation: sampled while exploring, the mode when evaluating.
    pub fn act(&self, observation: &[f32], deterministic: bool) -> Vec<f32> {
        self.actor.act(observation, deterministic, self.device)
    }

    /// min_j Q_j(s, a) of a pair of critics.
    fn min_q(critics: &[QCritic; 2], observation: &Tensor, action: &Tensor) -> Tensor {
        critics[0]
            .forward(observation, action)
            .minimum(&critics[1].forward(observation, action))
    }

    /// One gradient step of the critics, the actor and α, then the targets' Polyak step.
    pub fn update(&mut self, batch: &Batch) -> UpdateReport {
        let alpha = self.alpha();
        let c = &self.config;
        // y = s·r + γ(1 − d)(min_j Q̄_j(s′, a′) − α log π(a′|s′)), a′ ~ π(·|s′)   (eq. 3, 5)
        let target = tch::no_grad(|| {
            let (next_action, next_log_prob) = self.actor.sample(&batch.next_observations);
            let next_q = Self::min_q(&self.targets, &batch.next_observations, &next_action);
            c.reward_scale * &batch.rewards
                + c.gamma * (1.0 - &batch.terminals) * (next_q - &alpha * next_log_prob)
        });
        // J_Q = Σ_j ½ E[(Q_j(s, a) − y)²]   (eq. 5)
        let critic_loss = self
            .critics
            .iter()
            .map(|q| {
                0.5 * (q.forward(&batch.observations, &batch.actions) - &target)
                    .square()
                    .mean(Kind::Float)
            })
            .fold(
                Tensor::zeros([], (Kind::Float, self.device)),
                |sum, loss| sum + loss,
            );
        self.critic_optimizer.backward_step(&critic_loss);

        // J_π = E[α log π(ã|s) − min_j Q_j(s, ã)], ã ~ π(·|s) reparameterised   (eq. 7)
        let (action, log_prob) = self.actor.sample(&batch.observations);
        let q = Self::min_q(&self.critics, &batch.observations, &action);
        let actor_loss = (&alpha * &log_prob - q).mean(Kind::Float);
        self.actor_optimizer.backward_step(&actor_loss);

        // J(α) = E[−α (log π(ã|s) + H̄)], on log α   (eq. 18)
        if c.learn_alpha {
            let alpha_loss =
                -(&self.log_alpha * (log_prob.detach() + self.target_entropy)).mean(Kind::Float);
            self.alpha_optimizer.backward_step(&alpha_loss);
        }
        self.polyak();
        UpdateReport {
            critic_loss: critic_loss.double_value(&[]),
            actor_loss: actor_loss.double_value(&[]),
            alpha: alpha.double_value(&[0]),
            entropy: -log_prob.mean(Kind::Float).double_value(&[]),
        }
    }

    /// θ̄ ← τθ + (1 − τ)θ̄
    fn polyak(&mut self) {
        let tau = self.config.tau;
        let live = self.critic_store.variables();
        tch::no_grad(|| {
            for (name, mut target) in self.target_store.variables() {
                let source = &live[&name];
                target.copy_(&(&target * (1.0 - tau) + source * tau));
            }
        });
    }

    /// Every network, target, α and optimiser moment, named: what a checkpoint saves.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut state = Vec::new();
        for (prefix, store) in self.stores() {
            for (name, tensor) in store.variables() {
                state.push((format!("{prefix}.{name}"), tensor));
            }
        }
        for (prefix, optimizer) in self.optimizers() {
            state.extend(optimizer.state(&format!("adam.{prefix}.")));
        }
        state
    }

    /// Restores [`Sac::state`]; names the first tensor that is missing or of another shape.
    pub fn load_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), String> {
        for (prefix, store) in self.stores() {
            load_store(store, &format!("{prefix}."), saved)?;
        }
        for (prefix, optimizer) in self.optimizers_mut() {
            optimizer.load_state(&format!("adam.{prefix}."), saved)?;
        }
        Ok(())
    }

    /// The actor's weights alone: what `rtrl run` needs.
    pub fn policy_state(&self) -> Vec<(String, Tensor)> {
        self.actor_store.variables().into_iter().collect()
    }

    fn stores(&self) -> [(&'static str, &nn::VarStore); 4] {
        [
            ("actor", &self.actor_store),
            ("critic", &self.critic_store),
            ("target", &self.target_store),
            ("alpha", &self.alpha_store),
        ]
    }

    fn optimizers(&self) -> [(&'static str, &Adam); 3] {
        [
            ("actor", &self.actor_optimizer),
            ("critic", &self.critic_optimizer),
            ("alpha", &self.alpha_optimizer),
        ]
    }

    fn optimizers_mut(&mut self) -> [(&'static str, &mut Adam); 3] {
        [
            ("actor", &mut self.actor_optimizer),
            ("critic", &mut self.critic_optimizer),
            ("alpha", &mut self.alpha_optimizer),
        ]
    }
}

/// Copies `saved[prefix + name]` into each variable of `store`; names the first tensor that is
/// missing or of another shape.
fn load_store(
    store: &nn::VarStore,
    prefix: &str,
    saved: &HashMap<String, Tensor>,
) -> Result<(), String> {
    for (name, mut tensor) in store.variables() {
        let key = format!("{prefix}{name}");
        let value = saved.get(&key).ok_or_else(|| format!("{key} is missing"))?;
        if value.size() != tensor.size() {
            return Err(format!(
                "{key} has shape {:?}, this network {:?}",
                value.size(),
                tensor.size()
            ));
        }
        tch::no_grad(|| tensor.copy_(value));
    }
    Ok(())
}

/// A trained actor on its own, loaded from [`Sac::policy_state`]'s tensors.
pub struct Policy {
    _store: nn::VarStore,
    actor: Actor,
    device: Device,
}

impl Policy {
    pub fn new(
        observation_dim: usize,
        action_dim: usize,
        hidden: &[i64],
        weights: &HashMap<String, Tensor>,
        device: Device,
    ) -> Result<Self, String> {
        let mut store = nn::VarStore::new(device);
        let actor = Actor::new(
            &(store.root() / "actor"),
            observation_dim as i64,
            hidden,
            action_dim as i64,
        );
        load_store(&store, "", weights)?;
        store.freeze();
        Ok(Self {
            _store: store,
            actor,
            device,
        })
    }

    /// tanh(μ(s)): the policy's mode.
    pub fn act(&self, observation: &[f32]) -> Vec<f32> {
        self.actor.act(observation, true, self.device)
    }
}
