//! Policy weights on the wire: an actor's tensors and the shape that rebuilds it.

use std::collections::HashMap;

use env::{ImageShape, ObservationSpace};
use policy::{CnnShape, Policy, PolicyShape, Weights};

use super::proto;
use super::{RemoteError, truncated};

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

/// Decoded weights as tensors named and shaped as `like` (a learner's `policy_state`), on
/// the CPU; a clear error if one is missing or of another shape.
#[cfg(feature = "trainer")]
pub fn to_tensors(
    like: &[(String, tch::Tensor)],
    weights: &HashMap<String, Weights>,
) -> Result<Vec<(String, tch::Tensor)>, RemoteError> {
    like.iter()
        .map(|(name, tensor)| {
            let size = tensor.size();
            match weights.get(name) {
                Some(w) if w.shape.iter().map(|&d| d as i64).eq(size.iter().copied()) => Ok((
                    name.clone(),
                    tch::Tensor::from_slice(&w.values).view(&size[..]),
                )),
                Some(w) => Err(RemoteError::Weights(format!(
                    "{name} has shape {:?}, the actor's {size:?}",
                    w.shape
                ))),
                None => Err(RemoteError::Weights(format!("{name} is missing"))),
            }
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
    // The architecture first: nothing is decoded for a shape no actor can have.
    policy
        .validate()
        .map_err(|e| fail(format!("its shape: {}", e.0)))?;
    let mut tensors = HashMap::new();
    for tensor in &weights.tensors {
        let len = tensor
            .shape
            .iter()
            .try_fold(1i64, |n, &d| (d >= 0).then(|| n.checked_mul(d)).flatten())
            .ok_or_else(|| {
                fail(format!(
                    "{} has a bad shape {}",
                    truncated(&tensor.name),
                    truncated(&format!("{:?}", tensor.shape))
                ))
            })?;
        if len.checked_mul(4) != Some(tensor.data.len() as i64) {
            return Err(fail(format!(
                "{} has {} bytes for shape {}",
                truncated(&tensor.name),
                tensor.data.len(),
                truncated(&format!("{:?}", tensor.shape))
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The broadcast of an untrained lidar actor (83 floats, 3 actions, `hidden`).
    fn broadcast(hidden: Vec<i64>) -> proto::Weights {
        let shape = PolicyShape {
            observation_dim: 83,
            images: None,
            action_dim: 3,
            hidden: vec![8],
            cnn: CnnShape::default(),
        };
        let mut rng = rand::rng();
        let tensors = policy::untrained_weights(&shape, &mut rng).unwrap();
        let mut weights = encode(
            1,
            1,
            &shape,
            &tensors.into_iter().collect::<Vec<_>>(),
            (0, 0),
        );
        weights.shape.as_mut().unwrap().hidden = hidden;
        weights
    }

    #[test]
    fn hostile_shapes_are_refused_before_anything_is_built() {
        let space = ObservationSpace::floats(&[("speed", 1), ("lidar", 76), ("actions", 6)]);
        assert!(policy(&broadcast(vec![8]), &space, 3).is_ok());
        for (hidden, reason) in [
            (vec![-1], "hidden widths [-1] must lie in 1 … 65536"),
            (vec![1 << 40], "must lie in 1 … 65536"),
            (vec![1 << 16; 16], "parameters, more than 50000000"),
            (vec![8; 17], "is out of bounds"),
        ] {
            let error = policy(&broadcast(hidden.clone()), &space, 3).unwrap_err();
            assert!(error.to_string().contains(reason), "{hidden:?}: {error}");
        }
        // A tensor whose byte count overflows i64 once multiplied by 4, sent with no bytes.
        let mut overflowing = broadcast(vec![8]);
        overflowing.tensors[0].shape = vec![1 << 31, 1 << 31];
        overflowing.tensors[0].data.clear();
        let error = decode(&overflowing).unwrap_err();
        assert!(error.to_string().contains("0 bytes for shape"), "{error}");
        // 60,000 × 60,000 floats named by a megabyte: refused, and the message stays short.
        let mut named = broadcast(vec![8]);
        named.tensors[0].name = "n".repeat(1 << 20);
        named.tensors[0].shape = vec![60_000; 1000];
        let error = decode(&named).unwrap_err().to_string();
        assert!(
            error.len() < 300 && error.contains("bad shape"),
            "{}",
            error.len()
        );
    }
}
