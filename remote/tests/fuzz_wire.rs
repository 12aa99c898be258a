//! The network's decoders under mutated input (tests/common/mutation.rs): valid sample
//! batches (an image pipeline, frames included) and weights messages, decoded as the trainer
//! and the worker do. No input may panic, and none may make the decoder allocate more than a
//! frame stack's (or the policy's) worth beyond its input.

#[path = "../../tests/common/mutation.rs"]
mod mutation;

use env::{ImageShape, Observation, ObservationSpace};
use mutation::fuzz;
use policy::{InputShape, PolicyShape};
use prost::Message;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use remote::proto::{SampleBatch, Weights};
use remote::samples::OwnedStep;
use remote::{SampleDecoder, SampleEncoder, weights};

const SHAPE: ImageShape = ImageShape { depth: 4, side: 16 };

fn observation(value: u8) -> Observation {
    Observation {
        floats: vec![0.25, -0.5, 1.0],
        images: Some(vec![value; SHAPE.len()]),
    }
}

#[test]
fn mutated_sample_batches_never_panic_the_trainer_nor_allocate_past_a_stack() {
    let mut encoder = SampleEncoder::new("w", Some(SHAPE), false);
    encoder.start(&observation(1)).unwrap();
    for step in 0..6u8 {
        encoder
            .push(&OwnedStep {
                action: vec![0.5, -0.25],
                reward: f64::from(step) * 0.1,
                terminal: step == 5,
                end: step == 5,
                delays: None,
                next: observation(step * 40 + 2),
            })
            .unwrap();
    }
    let valid = encoder
        .take_batch(0, None)
        .unwrap()
        .unwrap()
        .encode_to_vec();
    let decoder = SampleDecoder::new(
        InputShape {
            floats: 3,
            images: Some(SHAPE),
        },
        2,
    );
    // A decoded batch is at most its observations' stacks (each a frame stack of bytes).
    let bound = 64 * SHAPE.len() + (1 << 20);
    let (cases, decoded) = fuzz(&valid, bound, |bytes| {
        SampleBatch::decode(bytes).is_ok_and(|batch| decoder.decode(&batch).is_ok())
    });
    eprintln!("{cases} mutated batches, {decoded} decoded whole");
    assert!(cases > 100, "only {cases} cases");
}

#[test]
fn mutated_weights_never_panic_a_worker_nor_allocate_past_the_policy() {
    let shape = PolicyShape {
        observation_dim: 3,
        images: Some(SHAPE),
        action_dim: 2,
        hidden: vec![16, 16],
        cnn: policy::CnnShape {
            channels: vec![4, 4],
            kernels: vec![3, 3],
        },
    };
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let tensors: Vec<_> = policy::untrained_weights(&shape, &mut rng)
        .unwrap()
        .into_iter()
        .collect();
    let valid = weights::encode(1, 1, &shape, &tensors, (0, 0)).encode_to_vec();
    let space = ObservationSpace {
        images: Some(SHAPE),
        ..ObservationSpace::floats(&[("speed", 1), ("lidar", 2)])
    };
    // The policy's own size, a few times over for building it.
    let bound = 16 * valid.len() + (1 << 20);
    let (cases, decoded) = fuzz(&valid, bound, |bytes| {
        Weights::decode(bytes).is_ok_and(|message| weights::policy(&message, &space, 2).is_ok())
    });
    eprintln!("{cases} mutated weights, {decoded} built into a policy");
    assert!(cases > 100, "only {cases} cases");
    assert!(
        decoded > 0,
        "no mutation kept the weights usable: the check is too strict"
    );
}
