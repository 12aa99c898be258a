//! Random action and observation delays on any turn-based env, as in the DCAC
//! paper's random-delay environments: every action (brain → world) and every observation
//! (world → brain) draws a transmission delay in steps; what arrives after something newer is
//! dropped; the rewards of observations the brain never sees are summed into the next one.

use std::collections::VecDeque;

use rand::{Rng, RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::observation::ActionBuffer;
use super::{
    ActionSpace, Delays, Env, EnvError, Info, LoopReport, Observation, ObservationSpace, Step,
    check_action,
};

/// Probabilities of 1, 2, …, 6 steps of delay of a real WiFi link at 20 ms steps
///.
pub const WIFI_PROBABILITIES: [f64; 6] = [0.3082, 0.5927, 0.0829, 0.0075, 0.0031, 0.0056];

/// How many steps an action or an observation takes to arrive.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(tag = "law", rename_all = "lowercase", deny_unknown_fields)]
pub enum DelayLaw {
    /// Always `steps`.
    Constant { steps: usize },
    /// Equally likely `low..=high`.
    Uniform { low: usize, high: usize },
    /// The measured WiFi law: 1 to 6 steps with [`WIFI_PROBABILITIES`].
    Wifi {},
}

impl DelayLaw {
    pub fn sample(&self, rng: &mut impl Rng) -> usize {
        match *self {
            Self::Constant { steps } => steps,
            Self::Uniform { low, high } => rng.random_range(low..=high),
            Self::Wifi {} => {
                let mut u: f64 = rng.random();
                for (k, p) in WIFI_PROBABILITIES.iter().enumerate() {
                    if u < *p {
                        return k + 1;
                    }
                    u -= p;
                }
                WIFI_PROBABILITIES.len()
            }
        }
    }

    /// The largest delay it can draw.
    pub fn max(&self) -> usize {
        match *self {
            Self::Constant { steps } => steps,
            Self::Uniform { high, .. } => high,
            Self::Wifi {} => WIFI_PROBABILITIES.len(),
        }
    }

    fn validate(&self, what: &str) -> Result<(), EnvError> {
        match *self {
            Self::Uniform { low, high } if low > high => Err(EnvError::Setup(format!(
                "[delays] {what}: uniform low = {low} is above high = {high}"
            ))),
            _ => Ok(()),
        }
    }
}

/// `[delays]` in the config.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct DelayConfig {
    /// Delay of observations, world → agent.
    pub observation: DelayLaw,
    /// Delay of actions, agent → world.
    pub action: DelayLaw,
    /// Append ω and κ, one-hot, to the observation.
    pub one_hot: bool,
}

impl Default for DelayConfig {
    fn default() -> Self {
        Self {
            observation: DelayLaw::Wifi {},
            action: DelayLaw::Wifi {},
            one_hot: true,
        }
    }
}

/// Something in transit: when it was sent (brain step) and when it arrives.
#[derive(Clone, Debug)]
struct Sent<T> {
    sent_at: u64,
    arrives_at: u64,
    item: T,
}

/// One direction of the link, newest first. Receiving gives the newest item that has arrived,
/// so an item overtaken by a newer one is never delivered.
#[derive(Clone, Debug)]
struct Link<T> {
    in_transit: VecDeque<Sent<T>>,
    /// Items kept: with delays of at most `max`, the newest arrived item is among the newest
    /// `max + 1`.
    keep: usize,
}

impl<T> Link<T> {
    fn new(max_delay: usize) -> Self {
        Self {
            in_transit: VecDeque::with_capacity(max_delay + 2),
            keep: max_delay + 1,
        }
    }

    fn send(&mut self, item: T, sent_at: u64, delay: usize) {
        self.in_transit.push_front(Sent {
            sent_at,
            arrives_at: sent_at + delay as u64,
            item,
        });
        self.in_transit.truncate(self.keep);
    }

    /// The newest item that has arrived by `now`.
    fn receive(&self, now: u64) -> Option<&Sent<T>> {
        self.in_transit.iter().find(|sent| sent.arrives_at <= now)
    }

    fn clear(&mut self) {
        self.in_transit.clear();
    }
}

/// An observation as the world sent it.
#[derive(Clone, Debug)]
struct Produced {
    observation: Observation,
    /// Sum of the world's rewards up to this observation.
    return_so_far: f64,
    terminated: bool,
    truncated: bool,
    info: Info,
    /// Steps between the applied action's sending and this observation.
    alpha: usize,
    /// Age, when this observation was sent, of the action the world applies next.
    kappa: usize,
}

/// `E` with random delays. Step `t`: the agent's action leaves; the world steps once with the
/// newest action that had arrived before and sends what it sees; the agent gets the newest
/// observation that has arrived, with the reward earned since the previous one it got.
pub struct DelayedEnv<E: Env> {
    env: E,
    config: DelayConfig,
    rng: ChaCha8Rng,
    default_action: Vec<f32>,
    /// Agent steps since the reset.
    now: u64,
    actions: Link<Vec<f32>>,
    observations: Link<Produced>,
    /// The action the world applies at its next step and when the agent sent it.
    next_action: (Vec<f32>, u64),
    /// The agent's last actions (K of them), oldest first.
    buffer: ActionBuffer,
    world_done: bool,
    /// Sum of the world's rewards so far.
    return_produced: f64,
    /// Sum of the rewards the agent has been given.
    return_delivered: f64,
    agent_done: bool,
}

impl<E: Env> DelayedEnv<E> {
    pub fn new(env: E, config: DelayConfig, seed: u64) -> Result<Self, EnvError> {
        config.observation.validate("observation")?;
        config.action.validate("action")?;
        let dim = env.action_space().dim;
        Ok(Self {
            buffer: ActionBuffer::new(Self::buffer_len(&config), dim),
            actions: Link::new(config.action.max()),
            observations: Link::new(config.observation.max()),
            env,
            rng: ChaCha8Rng::seed_from_u64(seed),
            default_action: vec![0.0; dim],
            now: 0,
            next_action: (vec![0.0; dim], 0),
            world_done: false,
            return_produced: 0.0,
            return_delivered: 0.0,
            agent_done: true,
            config,
        })
    }

    /// K = max(ω + α) = max ω + max κ + 1 actions: every action that may not have influenced
    /// the observation yet, up to the one the world applies next.
    fn buffer_len(config: &DelayConfig) -> usize {
        config.observation.max() + config.action.max() + 1
    }

    pub fn inner(&self) -> &E {
        &self.env
    }

    fn deliver(&mut self) -> (Observation, f64, bool, bool, Info) {
        let sent = self
            .observations
            .receive(self.now)
            .expect("the reset observation has always arrived");
        let produced = &sent.item;
        let delays = Delays {
            omega: (self.now - sent.sent_at) as usize,
            alpha: produced.alpha,
            kappa: produced.kappa,
        };
        let reward = produced.return_so_far - self.return_delivered;
        self.return_delivered = produced.return_so_far;
        let mut observation = produced.observation.clone();
        self.buffer.append_to(&mut observation);
        if self.config.one_hot {
            let one_hot = |value: usize, max: usize| {
                (0..=max).map(move |k| if k == value { 1.0 } else { 0.0 })
            };
            observation
                .floats
                .extend(one_hot(delays.omega, self.config.observation.max()));
            observation
                .floats
                .extend(one_hot(delays.kappa, self.config.action.max()));
        }
        let info = Info {
            delays: Some(delays),
            ..produced.info.clone()
        };
        (
            observation,
            reward,
            produced.terminated,
            produced.truncated,
            info,
        )
    }
}

impl<E: Env> Env for DelayedEnv<E> {
    fn pause(&mut self) -> Result<(), EnvError> {
        self.env.pause()
    }

    fn loop_report(&self) -> Option<LoopReport> {
        self.env.loop_report()
    }

    fn observation_space(&self) -> ObservationSpace {
        let space = self.buffer.extend_space(self.env.observation_space());
        if self.config.one_hot {
            space
                .and("omega", self.config.observation.max() + 1)
                .and("kappa", self.config.action.max() + 1)
        } else {
            space
        }
    }

    fn action_space(&self) -> ActionSpace {
        self.env.action_space()
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<(Observation, Info), EnvError> {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(0x9e37_79b9));
        }
        let (observation, info) = self.env.reset(seed)?;
        self.now = 0;
        self.buffer.reset(&self.default_action);
        self.actions.clear();
        self.actions.send(self.default_action.clone(), 0, 0);
        self.next_action = (self.default_action.clone(), 0);
        self.observations.clear();
        self.observations.send(
            Produced {
                observation,
                return_so_far: 0.0,
                terminated: false,
                truncated: false,
                info,
                alpha: 0,
                kappa: 0,
            },
            0,
            0,
        );
        self.world_done = false;
        self.return_produced = 0.0;
        self.return_delivered = 0.0;
        self.agent_done = false;
        let (observation, _, _, _, info) = self.deliver();
        Ok((observation, info))
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        check_action(self.action_space(), action)?;
        if self.agent_done {
            return Err(EnvError::EpisodeOver);
        }
        self.now += 1;
        let now = self.now;
        // At the agent: the action leaves.
        let delay = self.config.action.sample(&mut self.rng);
        self.actions.send(action.to_vec(), now, delay);
        self.buffer.push(action);
        // At the world: one step with the action chosen before, then the newest arrived one
        // becomes the next; the observation leaves. After its last step the world is still.
        if !self.world_done {
            let (applied, applied_sent_at) = self.next_action.clone();
            let step = self.env.step(&applied)?;
            let arrived = self
                .actions
                .receive(now)
                .expect("the reset's default action has always arrived");
            // The newest arrival is never older than the action applied, which had arrived.
            self.next_action = (arrived.item.clone(), arrived.sent_at);
            self.return_produced += step.reward;
            self.world_done = step.done();
            let produced = Produced {
                observation: step.observation,
                return_so_far: self.return_produced,
                terminated: step.terminated,
                truncated: step.truncated,
                info: step.info,
                alpha: (now - applied_sent_at) as usize,
                kappa: (now - self.next_action.1) as usize,
            };
            let delay = self.config.observation.sample(&mut self.rng);
            self.observations.send(produced, now, delay);
        }
        // At the agent: the newest observation that has arrived.
        let (observation, reward, terminated, truncated, info) = self.deliver();
        self.agent_done = terminated || truncated;
        Ok(Step {
            observation,
            reward,
            terminated,
            truncated,
            info,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_late_item_overtaken_by_a_newer_one_is_never_delivered() {
        let mut link = Link::new(3);
        link.send("slow", 0, 3);
        link.send("fast", 1, 0);
        assert_eq!(link.receive(0).map(|s| s.item), None);
        assert_eq!(link.receive(1).map(|s| s.item), Some("fast"));
        // "slow" arrives at 3 but "fast" is newer.
        assert_eq!(link.receive(3).map(|s| s.item), Some("fast"));
    }

    #[test]
    fn laws_stay_within_their_range() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let law = DelayLaw::Uniform { low: 2, high: 4 };
        let draws: Vec<usize> = (0..1000).map(|_| law.sample(&mut rng)).collect();
        assert!(draws.iter().all(|d| (2..=4).contains(d)));
        assert!((2..=4).all(|d| draws.contains(&d)));
        assert_eq!(DelayLaw::Constant { steps: 3 }.sample(&mut rng), 3);
        assert_eq!(DelayLaw::Wifi {}.max(), 6);
    }

    #[test]
    fn config_reads_from_toml() {
        let config: DelayConfig = toml::from_str(
            "one_hot = false\n[observation]\nlaw = \"uniform\"\nlow = 0\nhigh = 2\n\
             [action]\nlaw = \"constant\"\nsteps = 1\n",
        )
        .unwrap();
        assert_eq!(config.observation, DelayLaw::Uniform { low: 0, high: 2 });
        assert_eq!(config.action, DelayLaw::Constant { steps: 1 });
        let bad = toml::from_str::<DelayConfig>("[action]\nlaw = \"wifi\"\nsteps = 1\n");
        assert!(bad.is_err());
    }
}
