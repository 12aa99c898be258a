//! A sample batch whose frame carries a colour profile that inflates to 64 MiB (a few
//! kilobytes on the wire): the trainer's decoder allocates a frame's worth, not the profile.
//! A test binary of its own: it counts every allocation of the process.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use env::{ImageShape, Observation};
use policy::InputShape;
use remote::samples::OwnedStep;
use remote::{SampleDecoder, SampleEncoder};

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

/// An 8×8 grey PNG of `value`s with a colour profile of `profile` bytes (zeros: they
/// compress to almost nothing).
fn png_with_profile(value: u8, profile: usize) -> Vec<u8> {
    let mut info = png::Info::with_size(8, 8);
    info.color_type = png::ColorType::Grayscale;
    info.bit_depth = png::BitDepth::Eight;
    info.icc_profile = Some(vec![0; profile].into());
    let mut bytes = Vec::new();
    let mut writer = png::Encoder::with_info(&mut bytes, info)
        .unwrap()
        .write_header()
        .unwrap();
    writer.write_image_data(&[value; 64]).unwrap();
    writer.finish().unwrap();
    bytes
}

#[test]
fn a_frame_whose_colour_profile_inflates_to_64_mib_costs_a_frame_not_the_profile() {
    let shape = ImageShape { depth: 4, side: 8 };
    let observation = |value: u8| Observation {
        floats: vec![0.0; 2],
        images: Some(vec![value; shape.len()]),
    };
    let mut encoder = SampleEncoder::new("w", Some(shape), false);
    encoder.start(&observation(1)).unwrap();
    encoder
        .push(&OwnedStep {
            action: vec![0.0],
            reward: 0.0,
            terminal: false,
            end: false,
            delays: None,
            next: observation(2),
        })
        .unwrap();
    let mut batch = encoder.take_batch(0, None).unwrap().unwrap();
    let bomb = png_with_profile(1, 64 << 20);
    assert!(bomb.len() < 1 << 20, "{} bytes on the wire", bomb.len());
    batch.segments[0].first.as_mut().unwrap().frames[0] = bomb;
    let decoder = SampleDecoder::new(
        InputShape {
            floats: 2,
            images: Some(shape),
        },
        1,
    );

    let before = IN_USE.load(Ordering::Relaxed);
    PEAK.store(before, Ordering::Relaxed);
    let runs = decoder.decode(&batch).unwrap();
    let peak = PEAK.load(Ordering::Relaxed) - before;
    assert_eq!(runs[0].first, observation(1), "the frame's pixels, as sent");
    assert!(
        peak < 4 << 20,
        "decoding allocated {} KiB at its peak",
        peak >> 10
    );
}
