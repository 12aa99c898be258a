//! Soft Actor-Critic (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and Applications"):
//! twin Q critics with Polyak-averaged targets, a tanh-Gaussian actor, and a fixed or learned
//! entropy coefficient α.

use serde::{Deserialize, Serialize};
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor};

use super::memory::Batch;
use super::model::{Actor, QCritic};

/// `[sac]` in the config; defaults are the DCAC paper's (DESIGN.md §7).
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

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            learning_rate: 3e-4,
            gamma: 0.99,
            tau: 0.005,
            reward_scale: 5.0,
            alpha: 1.0,
            learn_alpha: false,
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
    actor_optimizer: nn::Optimizer,
    critic_store: nn::VarStore,
    critics: [QCritic; 2],
    critic_optimizer: nn::Optimizer,
    target_store: nn::VarStore,
    targets: [QCritic; 2],
    alpha_store: nn::VarStore,
    log_alpha: Tensor,
    alpha_optimizer: nn::Optimizer,
    target_entropy: f64,
}

fn twin(path: &nn::Path, observation: i64, action: i64, hidden: &[i64]) -> [QCritic; 2] {
    [
        QCritic::new(&(path / "q1"), observation, action, hidden),
        QCritic::new(&(path / "q2"), observation, action, hidden),
    ]
}

fn adam(store: &nn::VarStore, learning_rate: f64) -> Result<nn::Optimizer, tch::TchError> {
    nn::Adam::default().build(store, learning_rate)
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
            actor_optimizer: adam(&actor_store, config.learning_rate)?,
            critic_optimizer: adam(&critic_store, config.learning_rate)?,
            alpha_optimizer: adam(&alpha_store, config.learning_rate)?,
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
        tch::no_grad(|| {
            let input = Tensor::from_slice(observation)
                .to_device(self.device)
                .unsqueeze(0);
            let action = if deterministic {
                self.actor.deterministic(&input)
            } else {
                self.actor.sample(&input).0
            };
            Vec::<f32>::try_from(action.squeeze_dim(0).to_device(Device::Cpu))
                .expect("a float action vector")
        })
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

    /// Every variable store, named, for checkpoints.
    pub fn stores(&self) -> [(&'static str, &nn::VarStore); 4] {
        [
            ("actor", &self.actor_store),
            ("critic", &self.critic_store),
            ("target", &self.target_store),
            ("alpha", &self.alpha_store),
        ]
    }
}
