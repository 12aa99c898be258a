//! The limit lap: the fastest speed at each point of the centreline under the car's grip,
//! steering and engine limits, by a forward (acceleration) and a backward (braking) pass.

use crate::car::CarParams;
use crate::track::Track;

/// Speeds along the race, one per centreline sample from the start line to the finish.
#[derive(Clone, Debug)]
pub struct SpeedProfile {
    /// `speeds[k]` is the speed, m/s, `k` samples past the start line.
    pub speeds: Vec<f64>,
    spacing: f64,
    /// Time of the limit lap from a standing start, seconds.
    pub lap_time: f64,
}

impl SpeedProfile {
    pub fn new(track: &Track, car: &CarParams) -> Self {
        let spacing = track.spacing();
        let samples = (track.race_length / spacing).ceil() as usize + 1;
        let curvature_at = |k: usize| {
            let index = (track.start_index + k) % track.curvature.len();
            track.curvature[index.min(track.curvature.len() - 1)].abs()
        };
        let top_speed = top_speed(car);
        // Cornering limit of segment k: grip (v²κ ≤ grip) and steering (atan(Lκ) ≤ lock(v)).
        let corner_limit = |k: usize| {
            let kappa = curvature_at(k);
            if kappa < 1e-9 {
                return top_speed;
            }
            let grip = (car.lateral_grip / kappa).sqrt();
            let needed = (car.wheelbase * kappa).atan();
            let steering = car.steer_falloff_speed * (car.max_steer / needed - 1.0).max(0.0);
            grip.min(steering).min(top_speed)
        };
        let mut speeds: Vec<f64> = (0..samples)
            .map(|k| {
                let before = if k == 0 {
                    top_speed
                } else {
                    corner_limit(k - 1)
                };
                before.min(corner_limit(k))
            })
            .collect();
        // Forward pass: v²(k+1) ≤ v²(k) + 2·a(v(k))·ds, from a standing start.
        speeds[0] = 0.0;
        for k in 0..samples - 1 {
            let reachable = (speeds[k].powi(2)
                + 2.0 * car.full_throttle_accel(speeds[k]).max(0.0) * spacing)
                .sqrt();
            speeds[k + 1] = speeds[k + 1].min(reachable);
        }
        // Backward pass: v²(k) ≤ v²(k+1) + 2·brake·ds.
        for k in (0..samples - 1).rev() {
            let stoppable = (speeds[k + 1].powi(2) + 2.0 * car.brake_decel * spacing).sqrt();
            speeds[k] = speeds[k].min(stoppable);
        }
        let lap_time = speeds
            .windows(2)
            .map(|pair| 2.0 * spacing / (pair[0] + pair[1]).max(1e-6))
            .sum();
        Self {
            speeds,
            spacing,
            lap_time,
        }
    }

    /// The limit speed `progress` metres past the start line.
    pub fn speed_at(&self, progress: f64) -> f64 {
        let k = (progress / self.spacing).clamp(0.0, (self.speeds.len() - 1) as f64);
        let low = k.floor() as usize;
        let high = (low + 1).min(self.speeds.len() - 1);
        let t = k - low as f64;
        self.speeds[low] * (1.0 - t) + self.speeds[high] * t
    }
}

/// Where full throttle equals drag and rolling resistance, by bisection.
fn top_speed(car: &CarParams) -> f64 {
    let (mut low, mut high) = (0.0, 200.0);
    for _ in 0..60 {
        let mid = 0.5 * (low + high);
        if car.full_throttle_accel(mid) > 0.0 {
            low = mid;
        } else {
            high = mid;
        }
    }
    low
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn straight_lap_time_matches_the_kinematics() {
        let spec = crate::track::TrackSpec {
            name: "drag strip".into(),
            width: 16.0,
            border: 1.5,
            closed: false,
            segments: vec![crate::track::Segment::Straight { straight: 100.0 }],
        };
        let track = Track::build(&spec).unwrap();
        let car = CarParams {
            drag: 0.0,
            rolling: 0.0,
            power_per_mass: 1e9,
            ..CarParams::default()
        };
        // Constant 11 m/s² over 100 m: t = sqrt(2·100/11).
        let profile = SpeedProfile::new(&track, &car);
        let expected = (200.0f64 / 11.0).sqrt();
        assert!(
            (profile.lap_time - expected).abs() < 0.05,
            "{} vs {expected}",
            profile.lap_time
        );
    }

    #[test]
    fn corners_cap_the_speed_at_the_grip_limit() {
        let track = crate::catalogue::find("oval").unwrap();
        let car = CarParams::default();
        let profile = SpeedProfile::new(&track, &car);
        // Middle of the first 50 m-radius turn (200 m straight, then a 157 m half circle).
        let apex = profile.speed_at(200.0 + 78.0);
        let grip_limit = (car.lateral_grip * 50.0f64).sqrt();
        assert!((apex - grip_limit).abs() < 0.01, "{apex} vs {grip_limit}");
        assert!(
            profile.speed_at(190.0) > apex,
            "braking zone is faster than the apex"
        );
    }

    #[test]
    fn classic_is_a_45_second_track() {
        let track = crate::catalogue::find("classic").unwrap();
        let profile = SpeedProfile::new(&track, &CarParams::default());
        assert!(
            (35.0..50.0).contains(&profile.lap_time),
            "{}",
            profile.lap_time
        );
    }
}
