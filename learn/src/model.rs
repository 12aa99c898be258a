//! The networks: an input encoder (the floats as they are, or a CNN over the
//! image stack beside them), MLP bodies, the tanh-squashed Gaussian actor, the Q critics of SAC
//! and the state-value critics of RTAC and DCAC. Every network has an encoder of its own.

use env::Observation;
use policy::{CNN_STRIDE, CnnShape, InputShape, LOG_STD_MAX, LOG_STD_MIN};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use crate::config::Architecture;

/// A batch of observations as the networks take them: floats `[…, floats]` and grey images
/// `[…, depth, side, side]` as bytes (the encoder divides them by 256).
#[derive(Debug)]
pub struct ObservationBatch {
    pub floats: Tensor,
    pub images: Option<Tensor>,
}

impl ObservationBatch {
    /// One observation of `shape` as a batch of one.
    pub fn one(observation: &Observation, shape: &InputShape, device: Device) -> Self {
        let images = shape.images.map(|images| {
            let bytes = observation
                .images
                .as_deref()
                .expect("an image observation has images");
            let (depth, side) = (images.depth as i64, images.side as i64);
            Tensor::from_slice(bytes)
                .view([1, depth, side, side])
                .to_device(device)
        });
        Self {
            floats: Tensor::from_slice(&observation.floats)
                .to_device(device)
                .unsqueeze(0),
            images,
        }
    }

    pub fn shallow_clone(&self) -> Self {
        self.with_floats(self.floats.shallow_clone())
    }

    /// The same observations with other floats (a DCAC state with resampled actions).
    pub fn with_floats(&self, floats: Tensor) -> Self {
        Self {
            floats,
            images: self.images.as_ref().map(Tensor::shallow_clone),
        }
    }

    /// Entry `index` along the batch dimension `dim` of every part.
    pub fn select(&self, dim: i64, index: i64) -> Self {
        Self {
            floats: self.floats.select(dim, index),
            images: self.images.as_ref().map(|t| t.select(dim, index)),
        }
    }

    /// Entry `steps[b]` of row b along dimension 1 of every part: `[B, K, …]` → `[B, …]`.
    pub fn at_steps(&self, steps: &Tensor) -> Self {
        let pick = |t: &Tensor| {
            let size = t.size();
            let mut index_shape = vec![1i64; size.len()];
            index_shape[0] = size[0];
            let mut expanded = size.clone();
            expanded[1] = 1;
            let index = steps
                .view(index_shape.as_slice())
                .expand(expanded.as_slice(), false);
            t.gather(1, &index, false).squeeze_dim(1)
        };
        Self {
            floats: pick(&self.floats),
            images: self.images.as_ref().map(pick),
        }
    }

    pub fn detach(&self) -> Self {
        Self {
            floats: self.floats.detach(),
            images: self.images.as_ref().map(Tensor::detach),
        }
    }
}

/// Features of an observation: its floats, after the CNN's features when it has images.
#[derive(Debug)]
pub struct Encoder {
    cnn: Option<nn::Sequential>,
    /// Features it produces.
    pub width: i64,
}

impl Encoder {
    pub fn new(path: &nn::Path, input: &InputShape, cnn: &CnnShape) -> Self {
        let Some(images) = input.images else {
            return Self {
                cnn: None,
                width: input.floats as i64,
            };
        };
        let side = cnn
            .output_side(images.side)
            .expect("the CNN fits the images (checked by build_learner)");
        let mut net = nn::seq();
        let mut channels = images.depth as i64;
        for (k, (&out, &kernel)) in cnn.channels.iter().zip(&cnn.kernels).enumerate() {
            let conv = nn::ConvConfig {
                stride: CNN_STRIDE as i64,
                ..Default::default()
            };
            net = net
                .add(nn::conv2d(
                    path / format!("conv{k}"),
                    channels,
                    out,
                    kernel,
                    conv,
                ))
                .add_fn(|x| x.relu());
            channels = out;
        }
        Self {
            cnn: Some(net),
            width: channels * side * side + input.floats as i64,
        }
    }

    /// `[…, width]` features of observations with any leading dimensions.
    pub fn forward(&self, x: &ObservationBatch) -> Tensor {
        let (Some(cnn), Some(images)) = (&self.cnn, &x.images) else {
            assert!(
                self.cnn.is_none(),
                "a network with a CNN was given observations without images"
            );
            return x.floats.shallow_clone();
        };
        let size = images.size();
        let leading = &size[..size.len() - 3];
        let pixels = images
            .flatten(0, leading.len() as i64 - 1)
            .to_kind(Kind::Float)
            / 256.0;
        let features = cnn.forward(&pixels).flatten(1, -1);
        let features = features.view([leading, &[features.size()[1]]].concat().as_slice());
        Tensor::cat(&[features, x.floats.shallow_clone()], -1)
    }
}

/// The hidden layers `input → hidden…`, each followed by a ReLU (and preceded by a layer
/// normalisation when `normalised`), and their output width.
fn hidden_layers(
    path: &nn::Path,
    input: i64,
    hidden: &[i64],
    normalised: bool,
) -> (nn::Sequential, i64) {
    let mut net = nn::seq();
    let mut width = input;
    for (k, &size) in hidden.iter().enumerate() {
        net = net.add(nn::linear(
            path / format!("hidden{k}"),
            width,
            size,
            Default::default(),
        ));
        if normalised {
            net = net.add(nn::layer_norm(
                path / format!("norm{k}"),
                vec![size],
                Default::default(),
            ));
        }
        net = net.add_fn(|x| x.relu());
        width = size;
    }
    (net, width)
}

/// An encoder followed by hidden layers: the body every network starts with. `extra` floats
/// (SAC's action) join the encoder's features.
#[derive(Debug)]
struct Body {
    encoder: Encoder,
    hidden: nn::Sequential,
    width: i64,
}

impl Body {
    /// A critic's body (`critic`) has layer normalisation if the architecture asks for it.
    fn new(path: &nn::Path, architecture: &Architecture, extra: i64, critic: bool) -> Self {
        let encoder = Encoder::new(&(path / "encoder"), &architecture.input, &architecture.cnn);
        let (hidden, width) = hidden_layers(
            path,
            encoder.width + extra,
            &architecture.hidden,
            critic && architecture.critic_layer_norm,
        );
        Self {
            encoder,
            hidden,
            width,
        }
    }

    fn forward(&self, x: &ObservationBatch, extra: Option<&Tensor>) -> Tensor {
        let features = self.encoder.forward(x);
        let features = match extra {
            Some(extra) => Tensor::cat(&[&features, extra], -1),
            None => features,
        };
        self.hidden.forward(&features)
    }
}

/// π(a|s): a Gaussian over pre-squash actions u, squashed by tanh into [-1, 1].
#[derive(Debug)]
pub struct Actor {
    input: InputShape,
    body: Body,
    mean: nn::Linear,
    log_std: nn::Linear,
}

impl Actor {
    pub fn new(path: &nn::Path, architecture: &Architecture, action: i64) -> Self {
        let body = Body::new(&(path / "body"), architecture, 0, false);
        Self {
            input: architecture.input,
            mean: nn::linear(path / "mean", body.width, action, Default::default()),
            log_std: nn::linear(path / "log_std", body.width, action, Default::default()),
            body,
        }
    }

    fn gaussian(&self, observation: &ObservationBatch) -> (Tensor, Tensor) {
        let features = self.body.forward(observation, None);
        let log_std = self
            .log_std
            .forward(&features)
            .clamp(f64::from(LOG_STD_MIN), f64::from(LOG_STD_MAX));
        (self.mean.forward(&features), log_std)
    }

    /// A reparameterised sample a = tanh(μ + σε) and its log-probability
    /// log π(a|s) = Σ [log N(u; μ, σ) − log(1 − tanh²u)] (SAC, Haarnoja et al. 2018, eq. 21),
    /// with log(1 − tanh²u) = 2(log 2 − u − softplus(−2u)) for numerical stability.
    pub fn sample(&self, observation: &ObservationBatch) -> (Tensor, Tensor) {
        let (mean, log_std) = self.gaussian(observation);
        let noise = mean.randn_like();
        let u = &mean + log_std.exp() * &noise;
        let gaussian_log_prob: Tensor =
            noise.square() * -0.5 - &log_std - 0.5 * (2.0 * std::f64::consts::PI).ln();
        let squash_correction: Tensor =
            (std::f64::consts::LN_2 - &u - (&u * -2.0).softplus()) * 2.0;
        let log_prob =
            (gaussian_log_prob - squash_correction).sum_dim_intlist(-1, false, Kind::Float);
        (u.tanh(), log_prob)
    }

    /// The policy's mode, tanh(μ): what evaluation and `rtrl run` drive with.
    pub fn deterministic(&self, observation: &ObservationBatch) -> Tensor {
        self.gaussian(observation).0.tanh()
    }

    /// The action for one observation, sampled or the mode.
    pub fn act(&self, observation: &Observation, deterministic: bool, device: Device) -> Vec<f32> {
        self.one_action(observation, device, |input| {
            if deterministic {
                self.deterministic(input)
            } else {
                self.sample(input).0
            }
        })
    }

    /// tanh(μ + σε) for one observation and a given standard-normal ε (exploration noise
    /// correlated in time, `[train] exploration_correlation`).
    pub fn act_with_noise(
        &self,
        observation: &Observation,
        noise: &[f32],
        device: Device,
    ) -> Vec<f32> {
        self.one_action(observation, device, |input| {
            let (mean, log_std) = self.gaussian(input);
            let noise = Tensor::from_slice(noise).to_device(device).unsqueeze(0);
            (mean + log_std.exp() * noise).tanh()
        })
    }

    fn one_action(
        &self,
        observation: &Observation,
        device: Device,
        action: impl FnOnce(&ObservationBatch) -> Tensor,
    ) -> Vec<f32> {
        tch::no_grad(|| {
            let input = ObservationBatch::one(observation, &self.input, device);
            Vec::<f32>::try_from(action(&input).squeeze_dim(0).to_device(Device::Cpu))
                .expect("a float action vector")
        })
    }
}

/// Q(s, a): the observation's features and the action side by side, through an MLP.
#[derive(Debug)]
pub struct QCritic {
    body: Body,
    out: nn::Linear,
}

impl QCritic {
    pub fn new(path: &nn::Path, architecture: &Architecture, action: i64) -> Self {
        let body = Body::new(path, architecture, action, true);
        Self {
            out: nn::linear(path / "out", body.width, 1, Default::default()),
            body,
        }
    }

    /// Q(s, a), shape `[batch]`.
    pub fn forward(&self, observation: &ObservationBatch, action: &Tensor) -> Tensor {
        self.out
            .forward(&self.body.forward(observation, Some(action)))
            .squeeze_dim(-1)
    }
}

/// V(x): the (augmented) observation's features through an MLP, for RTAC and DCAC.
#[derive(Debug)]
pub struct VCritic {
    body: Body,
    out: nn::Linear,
}

impl VCritic {
    pub fn new(path: &nn::Path, architecture: &Architecture) -> Self {
        let body = Body::new(path, architecture, 0, true);
        Self {
            out: nn::linear(path / "out", body.width, 1, Default::default()),
            body,
        }
    }

    /// V(x) over any leading dimensions: `[…]`.
    pub fn forward(&self, observation: &ObservationBatch) -> Tensor {
        self.out
            .forward(&self.body.forward(observation, None))
            .squeeze_dim(-1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn at_steps_picks_each_rows_own_step_of_the_floats_and_the_images() {
        // Two rows of K = 3 steps: floats [2, 3, 2], images [2, 3, 1, 1, 1].
        let floats = Tensor::arange(12, (Kind::Float, Device::Cpu)).view([2, 3, 2]);
        let images = Tensor::arange(6, (Kind::Uint8, Device::Cpu)).view([2, 3, 1, 1, 1]);
        let batch = ObservationBatch {
            floats,
            images: Some(images),
        };
        let picked = batch.at_steps(&Tensor::from_slice(&[2i64, 0]));
        assert_eq!(picked.floats.size(), [2, 2]);
        // Row 0, step 2: floats 4, 5; row 1, step 0: floats 6, 7.
        assert_eq!(
            Vec::<f32>::try_from(picked.floats.flatten(0, -1)).unwrap(),
            [4.0, 5.0, 6.0, 7.0]
        );
        let images = picked.images.unwrap();
        assert_eq!(images.size(), [2, 1, 1, 1]);
        assert_eq!(Vec::<u8>::try_from(images.flatten(0, -1)).unwrap(), [2, 3]);
    }

    /// a = tanh(μ + σε) with the ε given: zero noise is the mode, and a noise of +1 and −1
    /// lands on either side of it by the same pre-squash distance σ.
    #[test]
    fn acting_with_given_noise_is_the_mode_moved_by_sigma_times_the_noise() {
        let store = nn::VarStore::new(Device::Cpu);
        let architecture = crate::LearnerConfig::default().architecture(InputShape::floats(5));
        let actor = Actor::new(&store.root(), &architecture, 3);
        let observation = Observation {
            floats: vec![0.3, -0.2, 0.5, 0.1, -0.4],
            images: None,
        };
        let mode = actor.act(&observation, true, Device::Cpu);
        assert_eq!(
            actor.act_with_noise(&observation, &[0.0; 3], Device::Cpu),
            mode
        );
        let up = actor.act_with_noise(&observation, &[1.0; 3], Device::Cpu);
        let down = actor.act_with_noise(&observation, &[-1.0; 3], Device::Cpu);
        for k in 0..3 {
            let centre = mode[k].atanh();
            let (above, below) = (up[k].atanh() - centre, centre - down[k].atanh());
            assert!(
                above > 0.0 && (above - below).abs() < 1e-3,
                "{k}: {above} {below}"
            );
        }
    }
}
