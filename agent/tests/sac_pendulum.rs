//! SAC learns the pendulum swing-up: seeded, on CPU, within 20,000 environment steps.

use agent::env::{Env, Pendulum};
use agent::learn::{Sac, SacConfig, TrainConfig, evaluate, train};
use tch::Device;

#[test]
fn sac_swings_the_pendulum_up_within_20000_steps() {
    tch::manual_seed(1);
    let mut env = Pendulum::new(200, 1);
    let config = SacConfig {
        learning_rate: 1e-3,
        reward_scale: 1.0,
        learn_alpha: true,
        hidden: vec![64, 64],
        ..SacConfig::default()
    };
    let space = env.observation_space();
    let mut sac = Sac::new(
        space.float_len(),
        env.action_space().dim,
        config,
        Device::Cpu,
    )
    .unwrap();
    let training = TrainConfig {
        steps: 20_000,
        start_steps: 1_000,
        ..TrainConfig::default()
    };
    let mut returns = Vec::new();
    train(&mut env, &mut sac, &training, 1, |episode| {
        returns.push(episode.episode_return);
    })
    .unwrap();
    assert_eq!(returns.len(), 100, "200-step episodes");
    let mut evaluation = Pendulum::new(200, 99);
    let mean: f64 = (0..10)
        .map(|k| {
            evaluate(&mut evaluation, &sac, Some(100 + k))
                .unwrap()
                .episode_return
        })
        .sum::<f64>()
        / 10.0;
    let first: f64 = returns[..5].iter().sum::<f64>() / 5.0;
    eprintln!("pendulum: first episodes {first:.0}, evaluation mean {mean:.0}");
    assert!(
        mean >= -300.0,
        "mean evaluation return {mean:.0} (random play ≈ {first:.0})"
    );
}
