//! The network's decoders under mutated input: valid sample batches (an image pipeline, frames
//! included) and weights messages, their bytes flipped, cut, repeated and spliced by a seeded
//! generator, then decoded as the trainer and the worker do. No input may panic, and none may
//! make the decoder allocate more than a frame stack's worth beyond its input. Bounded in time
//! (a few seconds) so it runs in every test run; `RTRL_FUZZ_SECONDS` runs it longer.
//! A test binary of its own: it counts every allocation of the process.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use env::{ImageShape, Observation, ObservationSpace};
use policy::{InputShape, PolicyShape};
use prost::Message;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use remote::proto::{SampleBatch, Weights};
use remote::samples::OwnedStep;
use remote::{SampleDecoder, SampleEncoder, weights};

/// The system allocator, counting the bytes in use and their peak.
struct Counting;

static IN_USE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let now = IN_USE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
        PEAK.fetch_max(now, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        IN_USE.fetch_sub(layout.size(), Ordering::Relaxed);
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static COUNTING: Counting = Counting;

const SHAPE: ImageShape = ImageShape { depth: 4, side: 16 };

fn seconds() -> Duration {
    let seconds = std::env::var("RTRL_FUZZ_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3.0);
    Duration::from_secs_f64(seconds)
}

/// `bytes` changed in one to four ways: bytes overwritten, a cut, a range repeated, a run of
/// 0xff (huge varints), a splice of another place.
fn mutate(bytes: &[u8], rng: &mut ChaCha8Rng) -> Vec<u8> {
    let mut out = bytes.to_vec();
    for _ in 0..rng.random_range(1..=4) {
        if out.is_empty() {
            out.push(rng.random());
            continue;
        }
        let at = rng.random_range(0..out.len());
        match rng.random_range(0..5) {
            0 => out[at] = rng.random(),
            1 => out.truncate(at),
            2 => {
                let end = (at + rng.random_range(1..64)).min(out.len());
                let copy = out[at..end].to_vec();
                out.splice(at..at, copy);
            }
            3 => {
                let run = vec![0xff; rng.random_range(1..12)];
                out.splice(at..at, run);
            }
            _ => {
                let from = rng.random_range(0..out.len());
                let end = (from + rng.random_range(1..32)).min(out.len());
                let copy = out[from..end].to_vec();
                let to = (at + copy.len()).min(out.len());
                out.splice(at..to, copy);
            }
        }
    }
    out
}

/// One fuzzing at a time: the allocation counter is the process's.
static ALONE: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Runs `decode` on mutations of `valid` for the test's time: no panic, and at most `bound`
/// bytes allocated beyond the input at any moment. The cases tried and how many decoded.
fn fuzz(valid: &[u8], bound: usize, mut decode: impl FnMut(&[u8]) -> bool) -> (usize, usize) {
    let _alone = ALONE
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let deadline = Instant::now() + seconds();
    let (mut cases, mut decoded) = (0, 0);
    while Instant::now() < deadline {
        let input = mutate(valid, &mut rng);
        let before = IN_USE.load(Ordering::Relaxed);
        PEAK.store(before, Ordering::Relaxed);
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| decode(&input)));
        let peak = PEAK.load(Ordering::Relaxed) - before;
        match outcome {
            Ok(ok) => decoded += usize::from(ok),
            Err(panic) => {
                eprintln!("case {cases} panicked ({} bytes)", input.len());
                std::fs::write(std::env::temp_dir().join("rtrl-fuzz-case"), &input).ok();
                std::panic::resume_unwind(panic);
            }
        }
        assert!(
            peak <= bound + 8 * input.len(),
            "case {cases} ({} bytes) allocated {} KiB at its peak",
            input.len(),
            peak >> 10
        );
        cases += 1;
    }
    (cases, decoded)
}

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
