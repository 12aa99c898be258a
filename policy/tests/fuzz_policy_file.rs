//! Policy files under mutated input (tests/common/mutation.rs): a valid `policy.safetensors`
//! (an image actor) with its bytes flipped, cut, repeated and spliced, read as `rtrl run` and
//! a worker read one. No file may panic the reader, and none may make it allocate more than
//! a few times the file.

#[path = "../../tests/common/mutation.rs"]
mod mutation;

use std::collections::HashMap;

use env::ImageShape;
use mutation::fuzz;
use policy::{CnnShape, PolicyFile, PolicyShape, untrained_weights};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use safetensors::{Dtype, tensor::TensorView};

#[test]
fn mutated_policy_files_never_panic_the_reader_nor_allocate_past_a_few_files() {
    let shape = PolicyShape {
        observation_dim: 3,
        images: Some(ImageShape { depth: 4, side: 16 }),
        action_dim: 2,
        hidden: vec![16, 16],
        cnn: CnnShape {
            channels: vec![4, 4],
            kernels: vec![3, 3],
        },
    };
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let weights = untrained_weights(&shape, &mut rng).unwrap();
    let bytes: HashMap<String, Vec<u8>> = weights
        .iter()
        .map(|(name, w)| {
            let data = w.values.iter().flat_map(|v| v.to_le_bytes()).collect();
            (name.clone(), data)
        })
        .collect();
    let views: Vec<(String, TensorView<'_>)> = weights
        .iter()
        .map(|(name, w)| {
            let view = TensorView::new(Dtype::F32, w.shape.clone(), &bytes[name]).unwrap();
            (name.clone(), view)
        })
        .collect();
    let metadata = HashMap::from([(
        policy::POLICY_KEY.to_string(),
        serde_json::to_string(&shape).unwrap(),
    )]);
    let valid = safetensors::serialize(views, &Some(metadata)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("policy.safetensors");
    std::fs::write(&path, &valid).unwrap();
    PolicyFile::read(&path).expect("the valid file reads");

    let bound = 8 * valid.len() + (1 << 20);
    let (cases, read) = fuzz(&valid, bound, |file| {
        std::fs::write(&path, file).unwrap();
        PolicyFile::read(&path).is_ok()
    });
    eprintln!("{cases} mutated policy files, {read} read whole");
    assert!(cases > 100, "only {cases} cases");
}
