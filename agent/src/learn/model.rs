//! The networks: MLP bodies, the tanh-squashed Gaussian actor and the twin Q critics of SAC
//! (DESIGN.md §7).

use tch::nn::{self, Module};
use tch::{Device, Tensor};

/// Bounds of the actor's log standard deviation. The lower one is −5 (as CleanRL's SAC), not
/// the reference implementation's −20: on the racing task a fixed small α let the policy's
/// entropy fall to −9, it stopped exploring, and once it had learned to stop it never tried
/// to drive again.
const LOG_STD_MIN: f64 = -5.0;
const LOG_STD_MAX: f64 = 2.0;

/// The hidden layers `input → hidden…`, each followed by a ReLU, and their output width.
fn hidden_layers(path: &nn::Path, input: i64, hidden: &[i64]) -> (nn::Sequential, i64) {
    let mut net = nn::seq();
    let mut width = input;
    for (k, &size) in hidden.iter().enumerate() {
        net = net
            .add(nn::linear(
                path / format!("hidden{k}"),
                width,
                size,
                Default::default(),
            ))
            .add_fn(|x| x.relu());
        width = size;
    }
    (net, width)
}

/// `input → hidden… → output`, ReLU between layers, none after the last.
pub fn mlp(path: &nn::Path, input: i64, hidden: &[i64], output: i64) -> nn::Sequential {
    let (net, width) = hidden_layers(path, input, hidden);
    net.add(nn::linear(path / "out", width, output, Default::default()))
}

/// π(a|s): a Gaussian over pre-squash actions u, squashed by tanh into [-1, 1].
#[derive(Debug)]
pub struct Actor {
    body: nn::Sequential,
    mean: nn::Linear,
    log_std: nn::Linear,
}

impl Actor {
    pub fn new(path: &nn::Path, observation: i64, hidden: &[i64], action: i64) -> Self {
        let (body, width) = hidden_layers(&(path / "body"), observation, hidden);
        Self {
            body,
            mean: nn::linear(path / "mean", width, action, Default::default()),
            log_std: nn::linear(path / "log_std", width, action, Default::default()),
        }
    }

    fn gaussian(&self, observation: &Tensor) -> (Tensor, Tensor) {
        let features = self.body.forward(observation);
        let log_std = self
            .log_std
            .forward(&features)
            .clamp(LOG_STD_MIN, LOG_STD_MAX);
        (self.mean.forward(&features), log_std)
    }

    /// A reparameterised sample a = tanh(μ + σε) and its log-probability
    /// log π(a|s) = Σ [log N(u; μ, σ) − log(1 − tanh²u)] (SAC, Haarnoja et al. 2018, eq. 21),
    /// with log(1 − tanh²u) = 2(log 2 − u − softplus(−2u)) for numerical stability.
    pub fn sample(&self, observation: &Tensor) -> (Tensor, Tensor) {
        let (mean, log_std) = self.gaussian(observation);
        let noise = mean.randn_like();
        let u = &mean + log_std.exp() * &noise;
        let gaussian_log_prob: Tensor =
            noise.square() * -0.5 - &log_std - 0.5 * (2.0 * std::f64::consts::PI).ln();
        let squash_correction: Tensor =
            (std::f64::consts::LN_2 - &u - (&u * -2.0).softplus()) * 2.0;
        let log_prob =
            (gaussian_log_prob - squash_correction).sum_dim_intlist(-1, false, tch::Kind::Float);
        (u.tanh(), log_prob)
    }

    /// The policy's mode, tanh(μ): what evaluation and `rtrl run` drive with.
    pub fn deterministic(&self, observation: &Tensor) -> Tensor {
        self.gaussian(observation).0.tanh()
    }

    /// The action for one observation, sampled or the mode.
    pub fn act(&self, observation: &[f32], deterministic: bool, device: Device) -> Vec<f32> {
        tch::no_grad(|| {
            let input = Tensor::from_slice(observation)
                .to_device(device)
                .unsqueeze(0);
            let action = if deterministic {
                self.deterministic(&input)
            } else {
                self.sample(&input).0
            };
            Vec::<f32>::try_from(action.squeeze_dim(0).to_device(Device::Cpu))
                .expect("a float action vector")
        })
    }
}

/// Q(s, a): an MLP over the observation and the action side by side.
#[derive(Debug)]
pub struct QCritic {
    net: nn::Sequential,
}

impl QCritic {
    pub fn new(path: &nn::Path, observation: i64, action: i64, hidden: &[i64]) -> Self {
        Self {
            net: mlp(path, observation + action, hidden, 1),
        }
    }

    /// Q(s, a), shape `[batch]`.
    pub fn forward(&self, observation: &Tensor, action: &Tensor) -> Tensor {
        self.net
            .forward(&Tensor::cat(&[observation, action], -1))
            .squeeze_dim(-1)
    }
}

/// V(x): an MLP over the (augmented) observation, for RTAC and DCAC.
#[derive(Debug)]
pub struct VCritic {
    net: nn::Sequential,
}

impl VCritic {
    pub fn new(path: &nn::Path, observation: i64, hidden: &[i64]) -> Self {
        Self {
            net: mlp(path, observation, hidden, 1),
        }
    }

    /// V(x) over the last dimension: `[…, obs]` → `[…]`.
    pub fn forward(&self, observation: &Tensor) -> Tensor {
        self.net.forward(observation).squeeze_dim(-1)
    }
}
