//! Random delays on a probe env whose observation is its step count and whose
//! log says which action it applied at each step.

use std::sync::{Arc, Mutex};

use env::delayed::WIFI_PROBABILITIES;
use env::{
    ActionSpace, DelayConfig, DelayLaw, DelayedEnv, Env, EnvError, Info, Observation,
    ObservationSpace, Step,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Observation: steps since reset. Reward: a fixed pseudo-random value per step. Ends after
/// `length` steps.
struct Probe {
    t: usize,
    length: usize,
    applied: Arc<Mutex<Vec<f32>>>,
}

fn reward_at(t: usize) -> f64 {
    ((t * 7919) % 13) as f64 - 4.0
}

impl Probe {
    fn new(length: usize) -> (Self, Arc<Mutex<Vec<f32>>>) {
        let applied = Arc::new(Mutex::new(Vec::new()));
        (
            Self {
                t: 0,
                length,
                applied: applied.clone(),
            },
            applied,
        )
    }

    fn observation(&self) -> Observation {
        Observation {
            floats: vec![self.t as f32],
            images: None,
        }
    }
}

impl Env for Probe {
    fn observation_space(&self) -> ObservationSpace {
        ObservationSpace::floats(&[("t", 1)])
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace { dim: 1 }
    }

    fn reset(&mut self, _seed: Option<u64>) -> Result<(Observation, Info), EnvError> {
        self.t = 0;
        self.applied.lock().unwrap().clear();
        Ok((self.observation(), Info::default()))
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        assert!(self.t < self.length, "stepped after the end");
        self.applied.lock().unwrap().push(action[0]);
        self.t += 1;
        Ok(Step {
            observation: self.observation(),
            reward: reward_at(self.t),
            terminated: self.t == self.length,
            truncated: false,
            info: Info::default(),
        })
    }
}

fn constant(steps: usize) -> DelayLaw {
    DelayLaw::Constant { steps }
}

#[test]
fn constant_delays_show_the_observation_from_t_minus_omega_and_apply_the_action_from_t_minus_alpha()
{
    for (observation_delay, action_delay) in [(0, 0), (2, 1), (3, 0), (1, 3)] {
        let (probe, applied) = Probe::new(1000);
        let config = DelayConfig {
            observation: constant(observation_delay),
            action: constant(action_delay),
            one_hot: true,
        };
        let mut env = DelayedEnv::new(probe, config, 7).unwrap();
        env.reset(Some(1)).unwrap();
        let space = env.observation_space();
        let k = observation_delay + action_delay + 1;
        assert_eq!(
            space.float_len(),
            1 + k + (observation_delay + 1) + (action_delay + 1)
        );
        let alpha = action_delay + 1;
        for t in 1..=40usize {
            // Action t is the number t; action 0 is the default (0).
            let step = env.step(&[t as f32]).unwrap();
            let seen = step.observation.floats[0] as usize;
            assert_eq!(
                seen,
                t.saturating_sub(observation_delay),
                "ω {observation_delay}, t {t}"
            );
            let delays = step.info.delays.unwrap();
            if t > observation_delay + alpha {
                assert_eq!(
                    (delays.omega, delays.alpha, delays.kappa),
                    (observation_delay, alpha, action_delay)
                );
            }
            // The K last actions, oldest first, then ω and κ one-hot.
            let floats = &step.observation.floats;
            let expected: Vec<f32> = (0..k).rev().map(|i| t.saturating_sub(i) as f32).collect();
            assert_eq!(&floats[1..1 + k], &expected[..]);
            let omega = &floats[1 + k..2 + k + observation_delay];
            let kappa = &floats[2 + k + observation_delay..];
            assert_eq!(omega.iter().sum::<f32>(), 1.0);
            assert_eq!(omega[delays.omega], 1.0);
            assert_eq!(kappa[delays.kappa], 1.0);
        }
        // World step j applied the agent's action from step j − α.
        let applied = applied.lock().unwrap();
        for (j, &action) in applied.iter().enumerate().map(|(i, a)| (i + 1, a)) {
            assert_eq!(
                action,
                j.saturating_sub(alpha) as f32,
                "α {alpha}, world step {j}"
            );
        }
    }
}

#[test]
fn superseded_observations_and_actions_are_never_delivered() {
    let (probe, applied) = Probe::new(2000);
    let config = DelayConfig {
        observation: DelayLaw::Uniform { low: 0, high: 4 },
        action: DelayLaw::Uniform { low: 0, high: 4 },
        one_hot: false,
    };
    let mut env = DelayedEnv::new(probe, config, 3).unwrap();
    env.reset(Some(3)).unwrap();
    let mut newest_seen = 0;
    let mut omegas = std::collections::BTreeSet::new();
    for t in 1..=1500usize {
        let step = env.step(&[t as f32]).unwrap();
        let seen = step.observation.floats[0] as usize;
        let delays = step.info.delays.unwrap();
        assert!(
            seen >= newest_seen,
            "t {t}: got step {seen} after {newest_seen}"
        );
        assert_eq!(seen, t - delays.omega, "ω says how old it is");
        assert!(delays.omega <= 4 && delays.kappa <= 4 && delays.alpha <= 5);
        omegas.insert(delays.omega);
        newest_seen = seen;
    }
    assert!(omegas.len() >= 4, "delays vary: {omegas:?}");
    let applied = applied.lock().unwrap();
    assert!(
        applied.windows(2).all(|w| w[1] >= w[0]),
        "the world never goes back to an older action"
    );
    // Some actions were overtaken and never applied.
    assert!(applied.last().copied().unwrap() as usize > applied.len() / 2);
}

#[test]
fn the_reward_sum_over_an_episode_equals_the_undelayed_one() {
    let length = 300;
    let undelayed: f64 = (1..=length).map(reward_at).sum();
    for seed in 0..5 {
        let (probe, _) = Probe::new(length);
        let mut env = DelayedEnv::new(probe, DelayConfig::default(), seed).unwrap();
        env.reset(Some(seed)).unwrap();
        let mut total = 0.0;
        let mut steps = 0;
        loop {
            let step = env.step(&[0.0]).unwrap();
            total += step.reward;
            steps += 1;
            if step.done() {
                assert!(step.terminated);
                break;
            }
            assert!(steps < length + 10, "the episode must end");
        }
        assert!(
            steps >= length,
            "every world step happens before the end arrives"
        );
        assert!((total - undelayed).abs() < 1e-9, "{total} vs {undelayed}");
        assert!(matches!(env.step(&[0.0]), Err(EnvError::EpisodeOver)));
    }
}

#[test]
fn wifi_delay_frequencies_match_the_law() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let n = 200_000;
    let mut counts = [0usize; 6];
    for _ in 0..n {
        counts[DelayLaw::Wifi {}.sample(&mut rng) - 1] += 1;
    }
    for (k, (&count, &p)) in counts.iter().zip(&WIFI_PROBABILITIES).enumerate() {
        let observed = count as f64 / n as f64;
        let sigma = (p * (1.0 - p) / n as f64).sqrt();
        assert!(
            (observed - p).abs() < 4.0 * sigma,
            "{} steps: {observed:.4} vs {p} (σ {sigma:.5})",
            k + 1
        );
    }
}
