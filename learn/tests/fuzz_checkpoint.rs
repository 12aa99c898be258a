//! Checkpoint files under mutated input (tests/common/mutation.rs): a valid learner file
//! (f32 and i64 tensors, JSON counters in its metadata) with its bytes flipped, cut, repeated
//! and spliced, read as `--resume` reads one. No file may panic the reader, and none may make
//! it allocate (on Rust's side) more than a few times the file.

#![cfg(feature = "torch")]

#[path = "../../tests/common/mutation.rs"]
mod mutation;

use std::collections::BTreeMap;

use learn::TensorFile;
use learn::checkpoint::write;
use mutation::fuzz;
use tch::{Kind, Tensor};

#[test]
fn mutated_checkpoint_files_never_panic_the_reader_nor_allocate_past_a_few_files() {
    tch::manual_seed(0);
    let tensors = vec![
        (
            "q1.weight".to_string(),
            Tensor::randn([16, 8], (Kind::Float, tch::Device::Cpu)),
        ),
        (
            "q1.bias".to_string(),
            Tensor::randn([16], (Kind::Float, tch::Device::Cpu)),
        ),
        ("adam.step".to_string(), Tensor::from_slice(&[12i64, 40])),
    ];
    let metadata = BTreeMap::from([(
        "rtrl.counters".to_string(),
        r#"{"env_steps":1200,"updates":700,"episodes":9,"owed_updates":0.0,"wall_seconds":3.5,"next_eval":2500,"next_checkpoint":2000,"best":null}"#.to_string(),
    )]);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("learner.safetensors");
    write(&path, &tensors, metadata).unwrap();
    let valid = std::fs::read(&path).unwrap();
    TensorFile::read(&path).expect("the valid file reads");

    let bound = 8 * valid.len() + (1 << 20);
    let (cases, read) = fuzz(&valid, bound, |file| {
        std::fs::write(&path, file).unwrap();
        TensorFile::read(&path).is_ok_and(|file| file.metadata("rtrl.counters").is_ok())
    });
    eprintln!("{cases} mutated checkpoint files, {read} read whole");
    assert!(cases > 100, "only {cases} cases");
}
