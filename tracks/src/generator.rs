//! Seeded generator of valid point-to-point tracks: straights and turns drawn at random,
//! each piece kept only if the track stays drivable and does not touch itself.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::track::{Segment, Track, TrackSpec};

/// Race length the generator aims for, metres.
const TARGET_LENGTH: std::ops::Range<f64> = 900.0..2200.0;
/// Tries for one piece before the whole draw starts over.
const PIECE_TRIES: usize = 12;

/// The track of this seed: same seed, same track. Always valid (it passes [`Track::build`]).
pub fn generate(seed: u64) -> TrackSpec {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    loop {
        if let Some(spec) = draw(&mut rng, seed) {
            return spec;
        }
    }
}

fn draw(rng: &mut ChaCha8Rng, seed: u64) -> Option<TrackSpec> {
    let target = rng.random_range(TARGET_LENGTH);
    let mut spec = TrackSpec {
        name: format!("generated-{seed}"),
        width: 16.0,
        border: 1.5,
        closed: false,
        segments: vec![Segment::Straight {
            straight: rng.random_range(80.0..200.0),
        }],
    };
    let mut length = 0.0;
    let mut heading = 0.0f64;
    while length < target {
        let mut placed = false;
        for _ in 0..PIECE_TRIES {
            let radius = rng.random_range(20.0..140.0);
            // Lean against the way the track has already turned, so it does not spiral.
            let lean_left = rng.random_bool((0.5 - heading.to_degrees() / 720.0).clamp(0.1, 0.9));
            let degrees = rng.random_range(25.0..160.0f64);
            let turn = if lean_left { degrees } else { -degrees };
            let straight = rng.random_range(30.0..220.0);
            spec.segments.push(Segment::Turn { turn, radius });
            spec.segments.push(Segment::Straight { straight });
            if let Ok(track) = Track::build(&spec) {
                length = track.race_length;
                heading += turn.to_radians();
                placed = true;
                break;
            }
            spec.segments.truncate(spec.segments.len() - 2);
        }
        if !placed {
            return None;
        }
    }
    Some(spec)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_track_and_every_one_valid() {
        assert_eq!(generate(5), generate(5));
        assert_ne!(generate(5), generate(6));
        for seed in 0..20 {
            let spec = generate(seed);
            let track = Track::build(&spec).unwrap_or_else(|e| panic!("seed {seed}: {e}"));
            assert!(
                track.race_length >= TARGET_LENGTH.start,
                "seed {seed}: {}",
                track.race_length
            );
        }
    }
}
