//! DCAC learns the pendulum swing-up under random delays (actions 1–3 steps late, observations
//! 0–2 steps old), seeded, on CPU, within 10,000 environment steps; and refuses to learn from
//! steps without a delay.

use std::collections::BTreeMap;
use std::sync::atomic::AtomicBool;

use env::{
    ActionSpace, DelayConfig, DelayLaw, DelayedEnv, Env, EnvError, Info, Observation,
    ObservationSpace, Pendulum, Step,
};
use learn::{Algorithm, LearnerConfig, TrainConfig, TrainEvent, Trainer, build_learner};
use tch::Device;

fn delayed(seed: u64) -> DelayedEnv<Pendulum> {
    let config = DelayConfig {
        observation: DelayLaw::Uniform { low: 0, high: 2 },
        action: DelayLaw::Uniform { low: 1, high: 3 },
        one_hot: true,
    };
    DelayedEnv::new(Pendulum::new(200, seed), config, seed).unwrap()
}

/// A trainer of `config` on `env`, seed 1, its run folder in `dir`.
fn trainer<E: Env>(
    env: E,
    eval_env: E,
    config: LearnerConfig,
    training: TrainConfig,
    dir: &std::path::Path,
) -> Trainer<E> {
    let learner = build_learner(
        &env.observation_space(),
        env.action_space().dim,
        config,
        Device::Cpu,
    )
    .unwrap();
    Trainer::new(env, eval_env, learner, training, 1, dir, BTreeMap::new()).unwrap()
}

#[test]
fn dcac_swings_the_delayed_pendulum_up_within_10000_steps() {
    tch::manual_seed(1);
    let env = delayed(1);
    let config = LearnerConfig {
        algorithm: Algorithm::Dcac,
        // One time scale, as the pendulum was tuned.
        learning_rate: 1e-3,
        actor_learning_rate: Some(1e-3),
        reward_scale: 1.0,
        alpha: 0.2,
        learn_alpha: true,
        hidden: vec![64, 64],
        batch_size: 128,
        ..LearnerConfig::default()
    };
    let dir = tempfile::tempdir().unwrap();
    let training = TrainConfig {
        steps: 10_000,
        start_steps: 1_000,
        eval_every: 1_000_000,
        // One update a step, as the pendulum was tuned.
        updates_per_step: 1.0,
        ..TrainConfig::default()
    };
    let mut trainer = trainer(env, delayed(2), config, training, dir.path());
    let mut first = Vec::new();
    trainer
        .run(&AtomicBool::new(false), |event| {
            if let TrainEvent::Episode(e) = event {
                first.push(e.episode_return);
            }
        })
        .unwrap();
    let evaluations = trainer.evaluate(10).unwrap();
    let mean = evaluations
        .iter()
        .map(|e| e.report.episode_return)
        .sum::<f64>()
        / 10.0;
    let random = first[..5].iter().sum::<f64>() / 5.0;
    eprintln!("delayed pendulum, DCAC: first episodes {random:.0}, evaluation mean {mean:.0}");
    assert!(
        mean >= -300.0,
        "mean evaluation return {mean:.0} (random play ≈ {random:.0})"
    );
}

/// The delayed pendulum with the delays taken out of every step's info.
struct WithoutDelays(DelayedEnv<Pendulum>);

impl Env for WithoutDelays {
    fn observation_space(&self) -> ObservationSpace {
        self.0.observation_space()
    }
    fn action_space(&self) -> ActionSpace {
        self.0.action_space()
    }
    fn reset(&mut self, seed: Option<u64>) -> Result<(Observation, Info), EnvError> {
        self.0.reset(seed)
    }
    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        let mut step = self.0.step(action)?;
        step.info.delays = None;
        Ok(step)
    }
}

/// Why a DCAC run on `env` stops at its first step.
fn refusal<E: Env>(env: E, eval_env: E) -> String {
    let config = LearnerConfig {
        algorithm: Algorithm::Dcac,
        hidden: vec![8],
        ..LearnerConfig::default()
    };
    let dir = tempfile::tempdir().unwrap();
    let training = TrainConfig {
        steps: 100,
        ..TrainConfig::default()
    };
    let mut trainer = trainer(env, eval_env, config, training, dir.path());
    let error = trainer.run(&AtomicBool::new(false), |_| {}).unwrap_err();
    assert_eq!(trainer.memory().len(), 0, "nothing was stored");
    error.to_string()
}

#[test]
fn dcac_refuses_steps_without_a_delay_instead_of_training_on_a_biased_target() {
    let unknown = refusal(WithoutDelays(delayed(1)), WithoutDelays(delayed(2)));
    assert!(unknown.contains("does not report them"), "{unknown}");

    // A synthetic track that applies each action before the next observation.
    let sim = || {
        let config = env::SimConfig {
            track: "oval".into(),
            action_delay: 0,
            ..env::SimConfig::default()
        };
        env::SimEnv::new(&config, &Default::default(), 0).unwrap()
    };
    let zero = refusal(sim(), sim());
    assert!(zero.contains("total delay of at least one step"), "{zero}");
}
