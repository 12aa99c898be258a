//! A driver for any track: pure pursuit along the centreline for steering, the limit speed
//! profile (with a safety margin) for gas and brake.

use control::Action;

use crate::profile::SpeedProfile;
use crate::world::World;

#[derive(Clone, Debug)]
pub struct Autopilot {
    profile: SpeedProfile,
    /// Share of the limit speed it aims for.
    pub pace: f64,
}

impl Autopilot {
    pub fn new(world: &World) -> Self {
        Self {
            profile: SpeedProfile::new(world.track(), world.car()),
            pace: 0.9,
        }
    }

    pub fn profile(&self) -> &SpeedProfile {
        &self.profile
    }

    /// The action for the world as it is now.
    pub fn act(&self, world: &World) -> Action {
        let (track, car, state) = (world.track(), world.car(), world.state());
        let speed = state.speed.max(0.0);
        let s = track.start_s() + world.progress();

        // Pure pursuit: aim at the centreline point `lookahead` metres ahead; the arc through
        // it has curvature κ = 2·sin(α)/lookahead, needing a wheel angle atan(L·κ).
        let lookahead = (4.0 + 0.3 * speed).clamp(5.0, 30.0);
        let ([tx, ty], _) = track.at(s + lookahead);
        let [x, y] = state.position;
        let alpha = (ty - y).atan2(tx - x) - state.heading;
        let kappa = 2.0 * alpha.sin() / lookahead;
        let wheel_angle = (car.wheelbase * kappa).atan();
        // Steer input is right-positive; a left (positive) wheel angle is a negative input.
        let steer = -wheel_angle / car.steer_limit(speed);

        // Speed: the profile a little ahead (reaction time; off the standing start), at pace.
        let target = self.pace * self.profile.speed_at(world.progress() + 2.0 + 0.25 * speed);
        let error = target - speed;
        let (gas, brake) = if error > 0.0 {
            (error.min(1.0), 0.0)
        } else if error < -0.5 {
            (0.0, (-error / 3.0).min(1.0))
        } else {
            (0.0, 0.0)
        };
        Action::new(gas as f32, brake as f32, steer as f32)
    }

    /// The telemetry positions of every physics step of a fresh lap, from the start line to the
    /// finish, decisions every 50 ms: a demonstration for the progress reward. `None` when the
    /// lap does not finish within `max_seconds`.
    pub fn record_lap(&self, world: &mut World, max_seconds: f64) -> Option<Vec<[f64; 3]>> {
        world.reset();
        let mut positions = vec![world.telemetry().position()];
        while world.finish_time().is_none() {
            if world.time() >= max_seconds {
                return None;
            }
            let action = self.act(world);
            for _ in 0..10 {
                world.physics_step(action);
                positions.push(world.telemetry().position());
            }
        }
        Some(positions)
    }

    /// Drives a fresh lap to the finish (or until `max_seconds`), at `time_step` per decision.
    pub fn drive_lap(&self, world: &mut World, time_step: f64, max_seconds: f64) -> LapReport {
        world.reset();
        let mut trajectory = vec![world.state().position];
        while world.finish_time().is_none() && world.time() < max_seconds {
            let action = self.act(world);
            world.advance(action, time_step);
            trajectory.push(world.state().position);
        }
        LapReport {
            finish_time: world.finish_time(),
            wall_contacts: world.wall_contacts(),
            trajectory,
        }
    }
}

/// How an autopilot lap went.
#[derive(Clone, Debug)]
pub struct LapReport {
    pub finish_time: Option<f64>,
    pub wall_contacts: u64,
    /// Car positions, one per decision.
    pub trajectory: Vec<[f64; 2]>,
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::car::CarParams;
    use crate::catalogue::BUILT_IN;
    use crate::generator::generate;
    use crate::track::Track;

    fn lap(track: Track) -> (LapReport, f64) {
        let mut world = World::new(Arc::new(track), CarParams::default());
        let pilot = Autopilot::new(&world);
        let limit = pilot.profile().lap_time;
        (pilot.drive_lap(&mut world, 0.05, 600.0), limit)
    }

    #[test]
    fn finishes_every_built_in_track_without_touching_a_wall() {
        for (name, _) in BUILT_IN {
            let (report, limit) = lap(crate::catalogue::find(name).unwrap());
            let time = report
                .finish_time
                .unwrap_or_else(|| panic!("{name}: did not finish"));
            assert_eq!(report.wall_contacts, 0, "{name}");
            assert!(
                time > limit && time < 1.4 * limit,
                "{name}: {time} s vs limit {limit} s"
            );
        }
    }

    #[test]
    fn finishes_twenty_generated_tracks_without_touching_a_wall() {
        for seed in 0..20 {
            let (report, _) = lap(Track::build(&generate(seed)).unwrap());
            assert!(report.finish_time.is_some(), "seed {seed}: did not finish");
            assert_eq!(report.wall_contacts, 0, "seed {seed}");
        }
    }
}
