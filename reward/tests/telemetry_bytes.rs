//! Telemetry frames off the wire, as a property: any 44 or 56 bytes decode without a panic,
//! and a frame the client keeps (`implausible()` is `None`) is one a car can send — every
//! value finite, position and speed within their bounds, controls within their ranges — so
//! neither the reward nor `rtrl record` ever sees the rest. Frames are random bytes, and
//! plausible frames with one byte changed (the corruption a real feed would show).

use rand::{Rng, RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use reward::Telemetry;
use reward::telemetry::{EXTENDED_BYTES, EXTENDED_MAGIC, FRAME_BYTES};

fn plausible(rng: &mut impl Rng) -> Telemetry {
    let position = |rng: &mut dyn rand::Rng| rng.random_range(-2000.0..2000.0);
    Telemetry {
        speed: rng.random_range(0.0..400.0),
        distance: rng.random_range(0.0..10_000.0),
        x: position(rng),
        y: position(rng),
        z: position(rng),
        steer: rng.random_range(-1.0..=1.0),
        gas: rng.random_range(0.0..=1.0),
        brake: rng.random_range(0.0..=1.0),
        finished: 0.0,
        gear: rng.random_range(0.0..6.0),
        rpm: rng.random_range(0.0..12_000.0),
    }
}

/// What a kept frame must be.
fn assert_a_car_could_send(frame: &Telemetry) {
    assert!(frame.to_array().iter().all(|v| v.is_finite()), "{frame:?}");
    for v in [frame.x, frame.y, frame.z] {
        assert!(v.abs() <= Telemetry::MAX_POSITION, "{frame:?}");
    }
    assert!(frame.speed.abs() <= Telemetry::MAX_SPEED, "{frame:?}");
    assert!((-1.01..=1.01).contains(&frame.steer), "{frame:?}");
    for v in [frame.gas, frame.brake, frame.finished] {
        assert!((-0.01..=1.01).contains(&v), "{frame:?}");
    }
}

#[test]
fn any_bytes_decode_and_only_frames_a_car_could_send_are_kept() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (mut kept, mut refused) = (0, 0);
    for case in 0..200_000 {
        let mut plain = [0u8; FRAME_BYTES];
        let mut extended = [0u8; EXTENDED_BYTES];
        if case % 2 == 0 {
            rng.fill_bytes(&mut plain);
            rng.fill_bytes(&mut extended);
            extended[..4].copy_from_slice(&EXTENDED_MAGIC);
            extended[4..8].copy_from_slice(&1u32.to_le_bytes());
        } else {
            let frame = plausible(&mut rng);
            plain = frame.to_plain_bytes();
            extended = frame.to_extended_bytes(rng.random());
            plain[rng.random_range(0..FRAME_BYTES)] = rng.random();
            extended[rng.random_range(8..EXTENDED_BYTES)] = rng.random();
        }
        let decoded = [
            Some(Telemetry::from_plain_bytes(&plain)),
            Telemetry::from_extended_bytes(&extended).map(|(frame, _)| frame),
        ];
        for frame in decoded.into_iter().flatten() {
            match frame.implausible() {
                None => {
                    assert_a_car_could_send(&frame);
                    kept += 1;
                }
                Some(_) => refused += 1,
            }
        }
    }
    eprintln!("{kept} frames kept, {refused} refused");
    assert!(
        kept > 10_000 && refused > 10_000,
        "{kept} kept, {refused} refused"
    );
}
