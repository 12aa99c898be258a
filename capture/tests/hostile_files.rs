//! Recorded sequences that were tampered with or corrupted (tests/common/mutation.rs counts
//! the allocations): a frame whose colour profile inflates to 64 MiB, a frame far larger than
//! its sequence, and mutated `sequence.json` / `frames.jsonl`. Reading costs at most a frame's
//! worth and never panics.

#[path = "../../tests/common/mutation.rs"]
mod mutation;

use std::path::{Path, PathBuf};
use std::time::Instant;

use capture::{Frame, Sequence, SequenceWriter};
use image::ImageEncoder;
use image::codecs::png::PngEncoder;
use mutation::{fuzz, peak_allocation};

/// A sequence of two 8×8 frames in `dir`; its folder.
fn sequence(dir: &Path) -> PathBuf {
    let path = dir.join("recorded");
    let mut writer = SequenceWriter::create(&path, "test").unwrap();
    for shade in [10u8, 20] {
        let frame = Frame::from_rgba(8, 8, vec![shade; 8 * 8 * 4], Instant::now()).unwrap();
        writer.push(&frame, Some([0.5; 11]), None).unwrap();
    }
    writer.finish().unwrap()
}

/// A grey PNG of `width × height` zeros, with a colour profile of `profile` zero bytes (both
/// compress to almost nothing).
fn grey_png(width: u32, height: u32, profile: usize) -> Vec<u8> {
    let mut bytes = Vec::new();
    let mut encoder = PngEncoder::new(&mut bytes);
    if profile > 0 {
        encoder.set_icc_profile(vec![0; profile]).unwrap();
    }
    let pixels = vec![0u8; (width * height) as usize];
    encoder
        .write_image(&pixels, width, height, image::ExtendedColorType::L8)
        .unwrap();
    bytes
}

/// The file of frame 0 of the sequence in `dir`.
fn first_frame_file(dir: &Path) -> PathBuf {
    let sequence = Sequence::open(dir).unwrap();
    dir.join(&sequence.records()[0].file)
}

#[test]
fn a_frame_whose_colour_profile_inflates_to_64_mib_costs_a_frame_not_the_profile() {
    let dir = tempfile::tempdir().unwrap();
    let recorded = sequence(dir.path());
    let bomb = grey_png(8, 8, 64 << 20);
    assert!(bomb.len() < 1 << 20, "{} bytes on disk", bomb.len());
    std::fs::write(first_frame_file(&recorded), bomb).unwrap();
    let sequence = Sequence::open(&recorded).unwrap();
    let (frame, peak) = peak_allocation(|| sequence.frame(0));
    assert_eq!(
        frame.unwrap().rgba()[..4],
        [0, 0, 0, 255],
        "the frame's pixels, as stored"
    );
    assert!(
        peak < 4 << 20,
        "reading it allocated {} KiB at its peak",
        peak >> 10
    );
}

#[test]
fn a_frame_far_larger_than_its_sequence_is_refused_before_its_pixels_are_read() {
    let dir = tempfile::tempdir().unwrap();
    let recorded = sequence(dir.path());
    std::fs::write(first_frame_file(&recorded), grey_png(4096, 4096, 0)).unwrap();
    let sequence = Sequence::open(&recorded).unwrap();
    let (read, peak) = peak_allocation(|| sequence.frame(0));
    let error = read.unwrap_err().to_string();
    assert!(error.contains("frame"), "{error}");
    assert!(
        peak < 4 << 20,
        "refusing it allocated {} KiB at its peak",
        peak >> 10
    );
}

#[test]
fn a_sequence_claiming_a_hundred_million_frames_costs_what_it_lists() {
    let dir = tempfile::tempdir().unwrap();
    let recorded = sequence(dir.path());
    let meta = recorded.join("sequence.json");
    let mut claimed: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&meta).unwrap()).unwrap();
    claimed["frames"] = 100_000_000.into();
    std::fs::write(&meta, claimed.to_string()).unwrap();
    let (opened, peak) = peak_allocation(|| Sequence::open(&recorded));
    let error = opened.unwrap_err().to_string();
    assert!(error.contains("2 frames listed"), "{error}");
    assert!(
        peak < 1 << 20,
        "opening it allocated {} KiB at its peak",
        peak >> 10
    );
}

#[test]
fn mutated_sequence_files_never_panic_the_reader_nor_allocate_past_a_few_files() {
    let dir = tempfile::tempdir().unwrap();
    let recorded = sequence(dir.path());
    for name in ["sequence.json", "frames.jsonl"] {
        let path = recorded.join(name);
        let valid = std::fs::read(&path).unwrap();
        let bound = 64 * valid.len() + (1 << 20);
        let (cases, read) = fuzz(&valid, bound, |file| {
            std::fs::write(&path, file).unwrap();
            Sequence::open(&recorded).is_ok_and(|sequence| sequence.frame(0).is_ok())
        });
        std::fs::write(&path, &valid).unwrap();
        eprintln!("{cases} mutated {name}, {read} read");
        assert!(cases > 100, "only {cases} cases");
    }
}
