//! `cargo bench -p policy`: one action of the pure-Rust actor on one observation, for the
//! default lidar MLP (83 → 256 → 256 → 3) and the default image CNN (4×64×64, 64/64/128/128
//! channels, then 256 → 256). `rtrl bench --learn` times the libtorch actor beside it.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use env::{ImageShape, Observation};
use policy::{CnnShape, Policy, PolicyShape};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// An untrained actor of `shape` (inference costs the same whatever the weights).
fn random_policy(shape: PolicyShape) -> Policy {
    Policy::untrained(shape, &mut ChaCha8Rng::seed_from_u64(0)).expect("a valid shape")
}

fn inference(c: &mut Criterion) {
    let lidar = random_policy(PolicyShape {
        observation_dim: 83,
        images: None,
        action_dim: 3,
        hidden: vec![256, 256],
        cnn: CnnShape::default(),
    });
    let observation = Observation {
        floats: vec![0.3; 83],
        images: None,
    };
    c.bench_function("policy act, lidar MLP 83-256-256-3", |b| {
        b.iter(|| black_box(lidar.act(black_box(&observation))))
    });

    let images = ImageShape { depth: 4, side: 64 };
    let cnn = random_policy(PolicyShape {
        observation_dim: 9,
        images: Some(images),
        action_dim: 3,
        hidden: vec![256, 256],
        cnn: CnnShape::default(),
    });
    let observation = Observation {
        floats: vec![0.3; 9],
        images: Some((0..images.len()).map(|i| (i % 251) as u8).collect()),
    };
    c.bench_function("policy act, image CNN 4x64x64", |b| {
        b.iter(|| black_box(cnn.act(black_box(&observation))))
    });
}

criterion_group!(benches, inference);
criterion_main!(benches);
