//! What the trainer allocates for the worst sample batch a worker can send: its lengths are
//! checked on the wire before anything is allocated for them, so the peak of the whole decode
//! (the wire check, protobuf's decoding, the batch rebuilt into transitions) stays within 4×
//! the message's bytes plus the structs of a full batch (`wire::STRUCT_ALLOWANCE`, 32 MiB) for
//! every batch within `max_message_bytes` — measured by a counting global allocator around the
//! trainer's own decode path.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use env::ImageShape;
use image::ImageEncoder;
use policy::InputShape;
use prost::Message;
use remote::proto::{EpisodeSummary, Observation, SampleBatch, Segment, Step, Tensor, Weights};
use remote::{SampleDecoder, wire};

/// Counts the bytes held and the most held since the last [`Counting::reset`].
struct Counting;

static HELD: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

impl Counting {
    /// The most held above what was held when `f` started, while it ran.
    fn peak_during(f: impl FnOnce()) -> usize {
        let base = HELD.load(Ordering::SeqCst);
        PEAK.store(base, Ordering::SeqCst);
        f();
        PEAK.load(Ordering::SeqCst) - base
    }

    fn grew(size: usize) {
        let held = HELD.fetch_add(size, Ordering::SeqCst) + size;
        PEAK.fetch_max(held, Ordering::SeqCst);
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        Self::grew(layout.size());
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        HELD.fetch_sub(layout.size(), Ordering::SeqCst);
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // The old block and the new one are both held while the bytes move.
        Self::grew(new_size);
        let moved = unsafe { System.realloc(ptr, layout, new_size) };
        HELD.fetch_sub(layout.size(), Ordering::SeqCst);
        moved
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// The batches' size: a quarter of the default `max_message_bytes` keeps the test quick; the
/// bounds are ratios, the same at any size.
const MESSAGE_BYTES: usize = 16 << 20;

/// The lidar pipeline's shape: 83 floats, 3 actions.
fn lidar() -> SampleDecoder {
    SampleDecoder::new(
        InputShape {
            floats: 83,
            images: None,
        },
        3,
    )
}

/// A batch of `segment` repeated, with as many steps of `step` as fit in [`MESSAGE_BYTES`].
fn filled(step: Step, first: Option<Observation>) -> Vec<u8> {
    let per_step = step.encoded_len() + 3;
    let steps = (MESSAGE_BYTES - 1024) / per_step;
    SampleBatch {
        worker: "w".into(),
        segments: vec![Segment {
            first,
            steps: vec![step; steps],
        }],
        ..SampleBatch::default()
    }
    .encode_to_vec()
}

fn lidar_observation() -> Observation {
    Observation {
        floats: vec![0.5; 83],
        frames: vec![],
    }
}

/// The trainer's decode of `payload`: the wire check, protobuf, the transitions.
fn decode(payload: &[u8], decoder: &SampleDecoder) -> Result<usize, String> {
    let batch = wire::decode_batch(payload)?;
    let runs = decoder.decode(&batch).map_err(|e| e.to_string())?;
    Ok(runs.iter().map(|r| r.steps.len()).sum())
}

/// One test: the counts are the whole process's, and tests run in threads of one process.
#[test]
fn no_batch_within_the_message_limit_makes_the_trainer_allocate_past_its_bound() {
    hostile_and_honest_lidar_batches();
    image_steps_rebuild_their_stacks_within_the_decoded_bound();
    a_full_batch_of_a_small_envs_steps_decodes_within_the_struct_allowance();
}

fn hostile_and_honest_lidar_batches() {
    let honest_step = Step {
        action: vec![0.1, -0.2, 0.3],
        reward: 0.5,
        next: Some(lidar_observation()),
        ..Step::default()
    };
    let count = |bytes: usize, each: usize| (MESSAGE_BYTES - 1024) / bytes * each;
    let cases: Vec<(&str, Vec<u8>, bool)> = vec![
        (
            "honest lidar steps",
            filled(honest_step, Some(lidar_observation())),
            true,
        ),
        // Two bytes on the wire, a whole `Step` in memory, each.
        ("empty steps", filled(Step::default(), None), false),
        (
            "empty segments",
            SampleBatch {
                segments: vec![Segment::default(); count(2, 1)],
                ..SampleBatch::default()
            }
            .encode_to_vec(),
            false,
        ),
        (
            "empty episode summaries",
            SampleBatch {
                episodes: vec![EpisodeSummary::default(); count(2, 1)],
                ..SampleBatch::default()
            }
            .encode_to_vec(),
            false,
        ),
        (
            "empty frames",
            filled(
                Step {
                    next: Some(Observation {
                        floats: vec![],
                        frames: vec![vec![]; 1000],
                    }),
                    ..Step::default()
                },
                None,
            ),
            false,
        ),
        (
            "one observation of millions of floats",
            SampleBatch {
                segments: vec![Segment {
                    first: Some(Observation {
                        floats: vec![1.0; count(4, 1)],
                        frames: vec![],
                    }),
                    steps: vec![],
                }],
                ..SampleBatch::default()
            }
            .encode_to_vec(),
            false,
        ),
        (
            "tensor shapes of one-byte varints",
            SampleBatch {
                episodes: vec![EpisodeSummary {
                    policy: Some(Weights {
                        tensors: vec![Tensor {
                            name: "t".into(),
                            shape: vec![1; count(1, 1)],
                            data: vec![],
                        }],
                        ..Weights::default()
                    }),
                    ..EpisodeSummary::default()
                }],
                ..SampleBatch::default()
            }
            .encode_to_vec(),
            false,
        ),
    ];
    let decoder = lidar();
    for (case, payload, decodes) in cases {
        assert!(
            payload.len() <= MESSAGE_BYTES,
            "{case}: {} bytes",
            payload.len()
        );
        let mut outcome = Err(String::new());
        let peak = Counting::peak_during(|| outcome = decode(&payload, &decoder));
        let ratio = peak as f64 / payload.len() as f64;
        eprintln!(
            "{case}: {} bytes, peak {peak} bytes allocated ({ratio:.2}×): {outcome:?}",
            payload.len()
        );
        assert_eq!(outcome.is_ok(), decodes, "{case}: {outcome:?}");
        let bound = wire::MAX_DECODED_RATIO * payload.len() + wire::STRUCT_ALLOWANCE;
        assert!(peak <= bound, "{case}: {peak} bytes, {ratio:.2}× its bytes");
    }
}

fn image_steps_rebuild_their_stacks_within_the_decoded_bound() {
    // A step with no new frame keeps the previous stack: honest under a delay, and the
    // cheapest way to make the trainer build stacks. What it builds is bounded by the
    // decoder's MAX_DECODED_BYTES a batch (its stacks, which the memory then keeps), beyond
    // the wire bound.
    let shape = ImageShape { depth: 4, side: 64 };
    let decoder = SampleDecoder::new(
        InputShape {
            floats: 1,
            images: Some(shape),
        },
        1,
    );
    let frame = {
        let mut png = Vec::new();
        image::codecs::png::PngEncoder::new(&mut png)
            .write_image(&[0u8; 64 * 64], 64, 64, image::ExtendedColorType::L8)
            .unwrap();
        png
    };
    let first = Observation {
        floats: vec![0.0],
        frames: vec![frame; 4],
    };
    let step = Step {
        action: vec![0.0],
        next: Some(Observation {
            floats: vec![0.0],
            frames: vec![],
        }),
        ..Step::default()
    };
    let payload = SampleBatch {
        segments: vec![Segment {
            first: Some(first),
            steps: vec![step; 5_000],
        }],
        ..SampleBatch::default()
    }
    .encode_to_vec();
    let mut outcome = Err(String::new());
    let peak = Counting::peak_during(|| outcome = decode(&payload, &decoder));
    let stacks = 5_001 * shape.len();
    eprintln!(
        "{} bytes of image steps: peak {peak} bytes, their stacks {stacks}: {outcome:?}",
        payload.len()
    );
    assert_eq!(outcome, Ok(5_000));
    assert!(
        peak <= 4 * payload.len() + wire::STRUCT_ALLOWANCE + stacks
            && stacks <= remote::samples::MAX_DECODED_BYTES,
        "{peak}"
    );
}

fn a_full_batch_of_a_small_envs_steps_decodes_within_the_struct_allowance() {
    // The pendulum's steps: 3 floats and one action, a few dozen bytes each on the wire.
    let decoder = SampleDecoder::new(
        InputShape {
            floats: 3,
            images: None,
        },
        1,
    );
    let observation = Observation {
        floats: vec![0.5, -0.5, 0.1],
        frames: vec![],
    };
    let step = Step {
        action: vec![0.3],
        reward: -1.0,
        next: Some(observation.clone()),
        ..Step::default()
    };
    let payload = SampleBatch {
        segments: vec![Segment {
            first: Some(observation),
            steps: vec![step; remote::samples::MAX_BATCH_STEPS - 1],
        }],
        ..SampleBatch::default()
    }
    .encode_to_vec();
    let mut outcome = Err(String::new());
    let peak = Counting::peak_during(|| outcome = decode(&payload, &decoder));
    eprintln!(
        "{} bytes of pendulum steps: peak {peak} bytes: {outcome:?}",
        payload.len()
    );
    assert_eq!(outcome, Ok(remote::samples::MAX_BATCH_STEPS - 1));
    assert!(peak <= wire::MAX_DECODED_RATIO * payload.len() + wire::STRUCT_ALLOWANCE);
}
