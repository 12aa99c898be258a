//! Soft Actor-Critic (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and Applications"):
//! twin Q critics with Polyak-averaged targets, a tanh-Gaussian actor, and a fixed or learned
//! entropy coefficient α. With `[learner] critics = N > target_critics = M` it is REDQ (Chen et
//! al. 2021, "Randomized Ensembled Double Q-Learning"): N critics, each target the minimum of a
//! random M of them, the actor climbing their mean.

use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

use super::learner::{Learner, NetworkState, Networks, UpdateReport, ensemble_loss, minimum};
use super::memory::{Batch, ReplayMemory};
use super::mlp_sac::MlpSac;
use super::model::{ObservationBatch, QCritic};
use super::phases::PhaseClock;
use crate::config::LearnerConfig;
use policy::InputShape;

pub struct Sac {
    config: LearnerConfig,
    nets: Networks<QCritic>,
    /// The update written out, where it applies and is asked for.
    handwritten: Option<MlpSac>,
}

impl Sac {
    pub fn new(
        input: InputShape,
        action_dim: usize,
        config: LearnerConfig,
        device: Device,
    ) -> Result<Self, tch::TchError> {
        let architecture = config.architecture(input);
        let nets = Networks::new(&architecture, action_dim, &config, device, |path| {
            QCritic::new(path, &architecture, action_dim as i64)
        })?;
        let handwritten = config
            .handwritten_update
            .then(|| MlpSac::new(&nets, &architecture, action_dim).ok())
            .flatten();
        Ok(Self {
            config,
            nets,
            handwritten,
        })
    }

    pub fn device(&self) -> Device {
        self.nets.device
    }

    /// Qⱼ(s, a) of each of `critics`.
    fn estimates<'a>(
        critics: impl IntoIterator<Item = &'a QCritic>,
        observation: &ObservationBatch,
        action: &Tensor,
    ) -> Vec<Tensor> {
        critics
            .into_iter()
            .map(|q| q.forward(observation, action))
            .collect()
    }

    /// One gradient step of the critics, the actor and α, then the targets' Polyak step;
    /// `rng` draws REDQ's target subset.
    pub fn update_on(
        &mut self,
        batch: &Batch,
        rng: &mut ChaCha8Rng,
        clock: &mut PhaseClock,
    ) -> UpdateReport {
        if let Some(handwritten) = &mut self.handwritten {
            return handwritten.update(&mut self.nets, &self.config, batch, rng, clock);
        }
        let nets = &mut self.nets;
        let alpha = nets.entropy.alpha();
        let c = &self.config;
        // y = s·r + γ(1 − d)(min_{j∈M} Q̄_j(s′, a′) − α log π(a′|s′)), a′ ~ π(·|s′)
        // (eq. 3, 5; REDQ Alg. 1 line 7: M a random subset of the N targets)
        let target = tch::no_grad(|| {
            let (next_action, next_log_prob) = nets.actor.sample(&batch.next_observations);
            let targets = nets.target_subset(rng);
            let next_q = minimum(Self::estimates(
                targets,
                &batch.next_observations,
                &next_action,
            ));
            c.reward_scale * &batch.rewards
                + c.gamma * (1.0 - &batch.terminals) * (next_q - &alpha * next_log_prob)
        });
        clock.lap("target");
        // J_Q = Σ_j ½ E[(Q_j(s, a) − y)²]   (eq. 5; Huber's loss with `huber_delta`)
        let predictions = nets
            .critics
            .iter()
            .map(|q| q.forward(&batch.observations, &batch.actions));
        let critic_loss = ensemble_loss(predictions, &target, c.huber_delta);
        clock.lap("critic loss");
        let gradients = nets.critic_optimizer.gradients(&critic_loss);
        clock.lap("critic backward");
        nets.critic_optimizer.step(gradients);
        clock.lap("critic Adam");

        // J_π = E[α log π(ã|s) − min_j Q_j(s, ã)], ã ~ π(·|s) reparameterised   (eq. 7;
        // REDQ: the mean of the N critics instead of the minimum)
        let (action, log_prob) = nets.actor.sample(&batch.observations);
        let q = nets.actor_estimate(Self::estimates(&nets.critics, &batch.observations, &action));
        let actor_loss = (&alpha * &log_prob - q).mean(Kind::Float);
        clock.lap("actor loss");
        let gradients = nets.actor_optimizer.gradients(&actor_loss);
        clock.lap("actor backward");
        nets.actor_optimizer.step(gradients);
        clock.lap("actor Adam");
        nets.entropy.update(&log_prob);
        nets.polyak(c);
        clock.lap("α and Polyak");
        UpdateReport {
            critic_loss: critic_loss.double_value(&[]),
            actor_loss: actor_loss.double_value(&[]),
            alpha: alpha.double_value(&[0]),
            entropy: -log_prob.mean(Kind::Float).double_value(&[]),
        }
    }
}

impl Learner for Sac {
    fn config(&self) -> &LearnerConfig {
        &self.config
    }

    fn min_memory(&self) -> usize {
        1
    }

    fn update_timed(
        &mut self,
        memory: &ReplayMemory,
        rng: &mut ChaCha8Rng,
        clock: &mut PhaseClock,
    ) -> UpdateReport {
        let batch = memory.sample(self.config.batch_size, rng, self.device());
        clock.lap("sampling");
        let report = self.update_on(&batch, rng, clock);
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
