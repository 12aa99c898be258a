//! Policy weights on the wire: an actor's tensors and the shape that rebuilds it.

use std::collections::HashMap;

use env::{ImageShape, ObservationSpace};
use policy::{CnnShape, Policy, PolicyShape, Weights};

use super::RemoteError;
use super::proto;

/// An actor's tensors (a learner's `policy_state`) as plain weights.
#[cfg(feature = "trainer")]
pub fn from_tensors(tensors: &[(String, tch::Tensor)]) -> Vec<(String, Weights)> {
    use tch::{Device, Kind};
    tensors
        .iter()
        .map(|(name, tensor)| {
            let flat = tensor
                .to_device(Device::Cpu)
                .to_kind(Kind::Float)
                .contiguous()
                .view(-1);
            let weights = Weights {
                shape: tensor.size().iter().map(|&d| d as usize).collect(),
                values: Vec::<f32>::try_from(&flat).expect("a float tensor"),
            };
            (name.clone(), weights)
        })
        .collect()
}

/// The broadcast of an actor's `tensors`.
pub fn encode(
    run: u64,
    version: u64,
    shape: &PolicyShape,
    tensors: &[(String, Weights)],
    counters: (u64, u64),
) -> proto::Weights {
    let tensors = tensors
        .iter()
        .map(|(name, tensor)| proto::Tensor {
            name: name.clone(),
            shape: tensor.shape.iter().map(|&d| d as i64).collect(),
            data: tensor.values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        })
        .collect();
    proto::Weights {
        run,
        version,
        shape: Some(proto::PolicyShape {
            observation_dim: shape.observation_dim as u32,
            image_depth: shape.images.map_or(0, |i| i.depth as u32),
            image_side: shape.images.map_or(0, |i| i.side as u32),
            action_dim: shape.action_dim as u32,
            hidden: shape.hidden.clone(),
            cnn_channels: shape.cnn.channels.clone(),
            cnn_kernels: shape.cnn.kernels.clone(),
        }),
        tensors,
        updates: counters.0,
        env_steps: counters.1,
    }
}

/// The shape and tensors of a broadcast, every size checked.
pub fn decode(
    weights: &proto::Weights,
) -> Result<(PolicyShape, HashMap<String, Weights>), RemoteError> {
    let fail =
        |reason: String| RemoteError::Weights(format!("version {}: {reason}", weights.version));
    let shape = weights
        .shape
        .as_ref()
        .ok_or_else(|| fail("no shape".into()))?;
    let images = (shape.image_depth > 0).then_some(ImageShape {
        depth: shape.image_depth as usize,
        side: shape.image_side as usize,
    });
    let policy = PolicyShape {
        observation_dim: shape.observation_dim as usize,
        images,
        action_dim: shape.action_dim as usize,
        hidden: shape.hidden.clone(),
        cnn: CnnShape {
            channels: shape.cnn_channels.clone(),
            kernels: shape.cnn_kernels.clone(),
        },
    };
    let mut tensors = HashMap::new();
    for tensor in &weights.tensors {
        let len = tensor
            .shape
            .iter()
            .try_fold(1i64, |n, &d| (d >= 0).then(|| n.checked_mul(d)).flatten())
            .ok_or_else(|| {
                fail(format!(
                    "{} has a bad shape {:?}",
                    tensor.name, tensor.shape
                ))
            })?;
        if tensor.data.len() as i64 != len * 4 {
            return Err(fail(format!(
                "{} has {} bytes for shape {:?}",
                tensor.name,
                tensor.data.len(),
                tensor.shape
            )));
        }
        let values: Vec<f32> = tensor
            .data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let shape = tensor.shape.iter().map(|&d| d as usize).collect();
        tensors.insert(tensor.name.clone(), Weights { shape, values });
    }
    Ok((policy, tensors))
}

/// The actor of a broadcast, for an env whose observations are `space` and actions
/// `action_dim` long; a clear error if the trainer learns another shape.
pub fn policy(
    weights: &proto::Weights,
    space: &ObservationSpace,
    action_dim: usize,
) -> Result<Policy, RemoteError> {
    let (shape, tensors) = decode(weights)?;
    if (shape.observation_dim, shape.images, shape.action_dim)
        != (space.float_len(), space.images, action_dim)
    {
        return Err(RemoteError::Shape(format!(
            "the trainer's policy reads {} floats and images {:?} and makes {} actions; this \
             worker's env gives {} floats and images {:?} and takes {}: use the trainer's \
             pipeline, [lidar], [images] and [real_time] settings here",
            shape.observation_dim,
            shape.images,
            shape.action_dim,
            space.float_len(),
            space.images,
            action_dim
        )));
    }
    shape.validate().map_err(|e| RemoteError::Shape(e.0))?;
    Policy::from_weights(shape, &tensors)
        .map_err(|reason| RemoteError::Weights(format!("version {}: {reason}", weights.version)))
}
