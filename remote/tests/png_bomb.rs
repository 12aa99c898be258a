//! A sample batch whose frame carries a colour profile that inflates to 64 MiB (a few
//! kilobytes on the wire): the trainer's decoder allocates a frame's worth, not the profile.
//! A test binary of its own: it counts every allocation of the process (tests/common/mutation.rs).

#[path = "../../tests/common/mutation.rs"]
mod mutation;

use env::{ImageShape, Observation};
use mutation::peak_allocation;
use policy::InputShape;
use remote::samples::OwnedStep;
use remote::{SampleDecoder, SampleEncoder};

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

    let (runs, peak) = peak_allocation(|| decoder.decode(&batch).unwrap());
    assert_eq!(runs[0].first, observation(1), "the frame's pixels, as sent");
    assert!(
        peak < 4 << 20,
        "decoding allocated {} KiB at its peak",
        peak >> 10
    );
}
