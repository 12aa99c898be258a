//! The actor of a policy file: π(a|x), a Gaussian over pre-squash actions u, squashed by tanh
//! into [-1, 1] — the same network `learn` trains, run without libtorch.

use std::collections::HashMap;

use env::Observation;
use rand::{Rng, RngExt};

use crate::layers::{Conv2d, Dense, relu};
use crate::noise::standard_normal;
use crate::shape::{CNN_STRIDE, LOG_STD_MAX, LOG_STD_MIN, PolicyShape, ShapeError};

/// One named tensor: its shape and row-major values.
#[derive(Clone, Debug, PartialEq)]
pub struct Weights {
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
}

/// A trained actor: CNN (image pipeline), hidden layers, the mean and log-std heads.
#[derive(Clone, Debug)]
pub struct Policy {
    shape: PolicyShape,
    convolutions: Vec<Conv2d>,
    hidden: Vec<Dense>,
    mean: Dense,
    log_std: Dense,
}

/// One layer of an actor, named as `learn` saves it (libtorch's variable paths).
enum Layer {
    Conv {
        name: String,
        in_channels: usize,
        out: usize,
        kernel: usize,
    },
    Dense {
        name: String,
        inputs: usize,
        outputs: usize,
    },
}

impl Layer {
    /// `(weight, bias)` shapes.
    fn tensor_shapes(&self) -> (Vec<usize>, Vec<usize>) {
        match *self {
            Self::Conv {
                in_channels,
                out,
                kernel,
                ..
            } => (vec![out, in_channels, kernel, kernel], vec![out]),
            Self::Dense {
                inputs, outputs, ..
            } => (vec![outputs, inputs], vec![outputs]),
        }
    }

    fn name(&self) -> &str {
        match self {
            Self::Conv { name, .. } | Self::Dense { name, .. } => name,
        }
    }
}

/// The layers of an actor of `shape`, input to output: convolutions (image pipeline), hidden
/// layers, then the mean and log-std heads.
fn layers(shape: &PolicyShape) -> Vec<Layer> {
    let mut layers = Vec::new();
    let mut width = shape.observation_dim;
    if let Some(images) = shape.images {
        let (mut channels, mut side) = (images.depth, images.side);
        for (k, (&out, &kernel)) in shape
            .cnn
            .channels
            .iter()
            .zip(&shape.cnn.kernels)
            .enumerate()
        {
            let (out, kernel) = (out as usize, kernel as usize);
            layers.push(Layer::Conv {
                name: format!("actor.body.encoder.conv{k}"),
                in_channels: channels,
                out,
                kernel,
            });
            side = (side - kernel) / CNN_STRIDE + 1;
            channels = out;
        }
        width += channels * side * side;
    }
    for (k, &size) in shape.hidden.iter().enumerate() {
        layers.push(Layer::Dense {
            name: format!("actor.body.hidden{k}"),
            inputs: width,
            outputs: size as usize,
        });
        width = size as usize;
    }
    for head in ["mean", "log_std"] {
        layers.push(Layer::Dense {
            name: format!("actor.{head}"),
            inputs: width,
            outputs: shape.action_dim,
        });
    }
    layers
}

/// How many weights and biases an actor of `shape` has; the shape's dimensions are bounded
/// ([`PolicyShape::validate`]), so nothing here overflows.
pub(crate) fn parameters(shape: &PolicyShape) -> usize {
    layers(shape)
        .iter()
        .map(|layer| {
            let (weight, bias) = layer.tensor_shapes();
            weight.iter().product::<usize>() + bias.iter().product::<usize>()
        })
        .sum()
}

/// Weights for an untrained actor of `shape`, each uniform in ±1/√fan_in as libtorch
/// initialises its layers: what `rtrl bench` infers and broadcasts.
pub fn untrained_weights(
    shape: &PolicyShape,
    rng: &mut impl Rng,
) -> Result<HashMap<String, Weights>, ShapeError> {
    shape.validate()?;
    let mut weights = HashMap::new();
    for layer in layers(shape) {
        let (weight, bias) = layer.tensor_shapes();
        let bound = 1.0 / (weight[1..].iter().product::<usize>() as f32).sqrt();
        for (part, dims) in [("weight", weight), ("bias", bias)] {
            let values = (0..dims.iter().product())
                .map(|_| rng.random_range(-bound..bound))
                .collect();
            let name = format!("{}.{part}", layer.name());
            weights.insert(
                name,
                Weights {
                    shape: dims,
                    values,
                },
            );
        }
    }
    Ok(weights)
}

impl Policy {
    /// The actor of `shape` from its tensors; names the first missing or misshapen one.
    pub fn from_weights(
        shape: PolicyShape,
        weights: &HashMap<String, Weights>,
    ) -> Result<Self, ShapeError> {
        shape.validate()?;
        let take = |name: String, expected: Vec<usize>| -> Result<Vec<f32>, ShapeError> {
            let tensor = weights
                .get(&name)
                .ok_or_else(|| ShapeError(format!("{name} is missing")))?;
            if tensor.shape != expected || tensor.values.len() != expected.iter().product::<usize>()
            {
                return Err(ShapeError(format!(
                    "{name} has shape {:?}, this network {expected:?}",
                    tensor.shape
                )));
            }
            Ok(tensor.values.clone())
        };
        let mut convolutions = Vec::new();
        let mut dense = Vec::new();
        for layer in layers(&shape) {
            let (weight_shape, bias_shape) = layer.tensor_shapes();
            let weight = take(format!("{}.weight", layer.name()), weight_shape)?;
            let bias = take(format!("{}.bias", layer.name()), bias_shape)?;
            match layer {
                Layer::Conv {
                    in_channels,
                    kernel,
                    ..
                } => convolutions.push(Conv2d {
                    weight,
                    bias,
                    in_channels,
                    kernel,
                    stride: CNN_STRIDE,
                }),
                Layer::Dense { inputs, .. } => dense.push(Dense {
                    weight,
                    bias,
                    inputs,
                }),
            }
        }
        let log_std = dense.pop().expect("a log-std head");
        let mean = dense.pop().expect("a mean head");
        Ok(Self {
            shape,
            convolutions,
            hidden: dense,
            mean,
            log_std,
        })
    }

    /// An untrained actor of `shape` ([`untrained_weights`]).
    pub fn untrained(shape: PolicyShape, rng: &mut impl Rng) -> Result<Self, ShapeError> {
        let weights = untrained_weights(&shape, rng)?;
        Self::from_weights(shape, &weights)
    }

    pub fn shape(&self) -> &PolicyShape {
        &self.shape
    }

    /// μ(x) and log σ(x), the log-std clamped to [LOG_STD_MIN, LOG_STD_MAX].
    pub fn gaussian(&self, observation: &Observation) -> (Vec<f32>, Vec<f32>) {
        let mut x = self.features(observation);
        for layer in &self.hidden {
            x = layer.forward(&x);
            relu(&mut x);
        }
        let mut log_std = self.log_std.forward(&x);
        for v in &mut log_std {
            *v = v.clamp(LOG_STD_MIN, LOG_STD_MAX);
        }
        (self.mean.forward(&x), log_std)
    }

    /// tanh(μ(x)): the policy's mode, what evaluation and `rtrl run` drive with.
    pub fn act(&self, observation: &Observation) -> Vec<f32> {
        let (mean, _) = self.gaussian(observation);
        mean.into_iter().map(f32::tanh).collect()
    }

    /// tanh(μ + σε) for a given standard-normal ε: a sample of π(·|x).
    pub fn act_with_noise(&self, observation: &Observation, noise: &[f32]) -> Vec<f32> {
        let (mean, log_std) = self.gaussian(observation);
        mean.iter()
            .zip(&log_std)
            .zip(noise)
            .map(|((m, s), e)| (m + s.exp() * e).tanh())
            .collect()
    }

    /// tanh(u), u ~ N(μ(x), σ(x)): an action drawn from the policy (a worker exploring).
    pub fn sample(&self, observation: &Observation, rng: &mut impl Rng) -> Vec<f32> {
        let noise: Vec<f32> = (0..self.shape.action_dim)
            .map(|_| standard_normal(rng))
            .collect();
        self.act_with_noise(observation, &noise)
    }

    /// The encoder: the CNN's features of the image stack (divided by 256), then the floats.
    fn features(&self, observation: &Observation) -> Vec<f32> {
        assert_eq!(
            observation.floats.len(),
            self.shape.observation_dim,
            "an observation of the policy's size"
        );
        let Some(images) = self.shape.images else {
            return observation.floats.clone();
        };
        let bytes = observation
            .images
            .as_deref()
            .expect("an image observation has images");
        let mut x: Vec<f32> = bytes.iter().map(|&b| f32::from(b) / 256.0).collect();
        let mut side = images.side;
        let mut columns = Vec::new();
        for conv in &self.convolutions {
            x = conv.forward(&x, side, &mut columns);
            relu(&mut x);
            side = conv.output_side(side);
        }
        x.extend_from_slice(&observation.floats);
        x
    }
}
