//! The pure-Rust `policy` crate acts as the libtorch actor does: a policy file written by a
//! learner, read back without libtorch, gives the learner's own actions to within 1e-5 —
//! the mode and a sample for the same noise, for the lidar MLP and the image CNN.

use std::collections::BTreeMap;
use std::sync::Mutex;

use env::{ImageShape, Observation, ObservationSpace};
use learn::{Algorithm, LearnerConfig, Learning, TrainConfig, build_learner};
use policy::PolicyFile;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

/// libtorch's generator is shared by the tests of this binary.
static TORCH_RNG: Mutex<()> = Mutex::new(());

const TOLERANCE: f32 = 1e-5;

/// A learner of `space` with `config`'s networks, its policy file written and read back.
fn learner_and_policy_file(
    space: &ObservationSpace,
    config: LearnerConfig,
) -> (Learning, PolicyFile) {
    let dir = tempfile::tempdir().unwrap();
    let learner = build_learner(space, 3, config, Device::Cpu).unwrap();
    let learning = Learning::new(
        learner,
        space,
        3,
        TrainConfig::default(),
        dir.path(),
        BTreeMap::from([("note".to_string(), "equivalence".to_string())]),
    );
    let path = dir.path().join("policy.safetensors");
    learning.write_policy(&path).unwrap();
    let file = PolicyFile::read(&path).unwrap();
    assert_eq!(file.metadata("note").unwrap(), "equivalence");
    (learning, file)
}

fn random_observation(space: &ObservationSpace, rng: &mut ChaCha8Rng) -> Observation {
    Observation {
        floats: (0..space.float_len())
            .map(|_| rng.random_range(-2.0..2.0))
            .collect(),
        images: space
            .images
            .map(|shape| (0..shape.len()).map(|_| rng.random::<u8>()).collect()),
    }
}

fn assert_close(ours: &[f32], libtorch: &[f32], what: &str) {
    assert_eq!(ours.len(), libtorch.len());
    for (a, b) in ours.iter().zip(libtorch) {
        assert!(
            (a - b).abs() <= TOLERANCE,
            "{what}: policy {ours:?}, libtorch {libtorch:?}"
        );
    }
}

/// On 20 random observations, the mode and a sample for libtorch's own noise agree.
fn assert_same_actions(space: &ObservationSpace, config: LearnerConfig, seed: i64) {
    let _turn = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    tch::manual_seed(seed);
    let (learning, file) = learner_and_policy_file(space, config);
    let learner = learning.learner();
    let mut rng = ChaCha8Rng::seed_from_u64(seed as u64);
    for k in 0..20 {
        let observation = random_observation(space, &mut rng);
        let mode = learner.act(&observation, true);
        assert_close(&file.policy.act(&observation), &mode, "mode");
        // The actor draws ε = randn_like(μ): the same generator state gives the same ε.
        tch::manual_seed(seed + k);
        let noise = Tensor::randn([1, 3], (Kind::Float, Device::Cpu));
        let noise = Vec::<f32>::try_from(noise.view(-1)).unwrap();
        tch::manual_seed(seed + k);
        let sample = learner.act(&observation, false);
        assert_close(
            &file.policy.act_with_noise(&observation, &noise),
            &sample,
            "sample",
        );
    }
}

#[test]
fn the_lidar_mlp_acts_as_the_libtorch_actor() {
    let space = ObservationSpace::floats(&[("speed", 1), ("lidar", 76), ("actions", 6)]);
    let config = LearnerConfig {
        algorithm: Algorithm::Sac,
        ..LearnerConfig::default()
    };
    assert_same_actions(&space, config, 1);
}

#[test]
fn the_image_cnn_acts_as_the_libtorch_actor() {
    let space = ObservationSpace::floats(&[("speed", 3), ("actions", 6)])
        .with_images(ImageShape { depth: 4, side: 64 });
    assert_same_actions(&space, LearnerConfig::default(), 2);
}

#[test]
fn a_dcac_actor_acts_as_the_libtorch_actor() {
    let space = ObservationSpace::floats(&[("speed", 1), ("lidar", 76), ("actions", 6)]);
    let config = LearnerConfig {
        algorithm: Algorithm::Dcac,
        hidden: vec![64, 64],
        // Normalised critics leave the actor, and so the policy file, as they are.
        critic_layer_norm: true,
        ..LearnerConfig::default()
    };
    assert_same_actions(&space, config, 3);
}
