//! The synthetic world as a turn-based simulation: reset, advance by a time step under an
//! action, read telemetry, render. No allocation per step.

use std::sync::Arc;

use control::Action;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use reward::Telemetry;

use crate::car::{CarParams, CarState};
use crate::render::Pose;
use crate::track::Track;

/// Fixed physics step, seconds.
pub const PHYSICS_DT: f64 = 0.005;

/// One car on one track.
#[derive(Clone, Debug)]
pub struct World {
    track: Arc<Track>,
    car: CarParams,
    state: CarState,
    /// Simulated seconds since the start.
    time: f64,
    /// Arc length driven along the centreline since the start line (negative backwards).
    progress: f64,
    /// Path length the car has driven, metres.
    distance: f64,
    finish_time: Option<f64>,
    wall_contacts: u64,
    last_action: Action,
    start_spread: StartSpread,
}

/// How far a seeded reset may place the car from the exact start pose.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StartSpread {
    /// Largest sideways offset from the centreline, metres.
    pub lateral: f64,
    /// Largest heading error, radians.
    pub heading: f64,
}

impl World {
    pub fn new(track: Arc<Track>, car: CarParams) -> Self {
        let state = CarState::at_start(&track);
        Self {
            track,
            car,
            state,
            time: 0.0,
            progress: 0.0,
            distance: 0.0,
            finish_time: None,
            wall_contacts: 0,
            last_action: Action::default(),
            start_spread: StartSpread::default(),
        }
    }

    /// Seeded resets start within `spread` of the start pose (none by default: every start is
    /// the same, as in the game).
    pub fn with_start_spread(mut self, spread: StartSpread) -> Self {
        self.start_spread = spread;
        self
    }

    /// Back on the start line, standing still (a respawn).
    pub fn reset(&mut self) {
        let spread = self.start_spread;
        *self = Self::new(self.track.clone(), self.car.clone()).with_start_spread(spread);
    }

    /// A respawn with the start pose drawn from `seed` within the start spread.
    pub fn reset_with_seed(&mut self, seed: u64) {
        self.reset();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut draw = |limit: f64| {
            if limit > 0.0 {
                rng.random_range(-limit..=limit)
            } else {
                0.0
            }
        };
        let (lateral, heading) = (
            draw(self.start_spread.lateral),
            draw(self.start_spread.heading),
        );
        let normal = self.state.heading + std::f64::consts::FRAC_PI_2;
        self.state.position[0] += lateral * normal.cos();
        self.state.position[1] += lateral * normal.sin();
        self.state.heading += heading;
    }

    /// Advances `duration` seconds (rounded to whole physics steps, so under half a step is
    /// none) under `action`. After the finish the world stays as it was at the finish.
    pub fn advance(&mut self, action: Action, duration: f64) {
        let steps = (duration / PHYSICS_DT).round().max(0.0) as usize;
        for _ in 0..steps {
            self.physics_step(action);
        }
    }

    /// One fixed physics step.
    pub fn physics_step(&mut self, action: Action) {
        if self.finish_time.is_some() {
            return;
        }
        self.last_action = action;
        let before = self.state;
        self.state.step(&self.car, &self.track, action, PHYSICS_DT);
        self.time += PHYSICS_DT;
        self.distance += (self.state.position[0] - before.position[0])
            .hypot(self.state.position[1] - before.position[1]);
        self.wall_contacts += u64::from(self.state.wall_contact);
        self.progress += self.arc_between(before.track_s, self.state.track_s);
        if self.progress >= self.track.race_length {
            self.finish_time = Some(self.time);
        }
    }

    /// Signed arc length from `from` to `to` along the centreline (the short way round a loop).
    fn arc_between(&self, from: f64, to: f64) -> f64 {
        let along = to - from;
        if self.track.closed {
            let length = self.track.length();
            (along + length / 2.0).rem_euclid(length) - length / 2.0
        } else {
            along
        }
    }

    pub fn track(&self) -> &Arc<Track> {
        &self.track
    }

    pub fn car(&self) -> &CarParams {
        &self.car
    }

    pub fn state(&self) -> &CarState {
        &self.state
    }

    pub fn time(&self) -> f64 {
        self.time
    }

    /// Metres along the centreline past the start line.
    pub fn progress(&self) -> f64 {
        self.progress
    }

    pub fn finish_time(&self) -> Option<f64> {
        self.finish_time
    }

    /// Physics steps that touched a wall since the start.
    pub fn wall_contacts(&self) -> u64 {
        self.wall_contacts
    }

    /// Where the camera is.
    pub fn pose(&self) -> Pose {
        Pose {
            position: self.state.position,
            heading: self.state.heading,
        }
    }

    /// What the game's plugin would send now: km/h, metres, `y` up.
    pub fn telemetry(&self) -> Telemetry {
        let [x, z] = self.state.position;
        Telemetry {
            speed: (self.state.speed * 3.6) as f32,
            distance: self.distance as f32,
            x: x as f32,
            y: 0.0,
            z: z as f32,
            steer: self.last_action.steer,
            gas: self.last_action.throttle(),
            brake: if self.last_action.braking() > 0.0 {
                1.0
            } else {
                0.0
            },
            finished: if self.finish_time.is_some() { 1.0 } else { 0.0 },
            gear: self.state.gear(&self.car) as f32,
            rpm: self.state.rpm(&self.car) as f32,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autopilot::Autopilot;
    use crate::generator::generate;
    use crate::render::{Appearance, Camera, Raster, Renderer};

    /// Frames and telemetry bytes of an autopilot drive from a seeded start.
    fn drive(seed: u64) -> (Vec<u8>, Vec<u8>) {
        let track = Arc::new(Track::build(&generate(seed)).unwrap());
        let spread = StartSpread {
            lateral: 2.0,
            heading: 0.05,
        };
        let mut world = World::new(track.clone(), CarParams::default()).with_start_spread(spread);
        world.reset_with_seed(seed);
        let pilot = Autopilot::new(&world);
        let raster = Arc::new(Raster::new(&track));
        let look = Appearance::varied(seed);
        let renderer = Renderer::new(&track, raster, 256, 128, Camera::default(), look);
        let (mut frames, mut telemetry) = (Vec::new(), Vec::new());
        let mut frame = vec![0; 4 * 256 * 128];
        for _ in 0..100 {
            world.advance(pilot.act(&world), 0.05);
            renderer.render(world.pose(), &mut frame);
            frames.extend_from_slice(&frame);
            telemetry.extend_from_slice(&world.telemetry().to_plain_bytes());
        }
        (frames, telemetry)
    }

    #[test]
    fn same_seed_same_frames_and_telemetry_bit_for_bit() {
        let (frames, telemetry) = drive(4);
        let (again_frames, again_telemetry) = drive(4);
        assert!(frames == again_frames, "frames differ");
        assert_eq!(telemetry, again_telemetry);
        let (other_frames, _) = drive(5);
        assert!(frames != other_frames, "another seed drew the same");
    }

    #[test]
    fn seeded_start_stays_within_the_spread() {
        let track = Arc::new(crate::catalogue::find("oval").unwrap());
        let spread = StartSpread {
            lateral: 1.5,
            heading: 0.1,
        };
        let mut world = World::new(track.clone(), CarParams::default()).with_start_spread(spread);
        for seed in 0..20 {
            world.reset_with_seed(seed);
            let [_, y] = world.state().position;
            assert!(y.abs() <= 1.5 && world.state().heading.abs() <= 0.1);
        }
        world.reset();
        assert_eq!(world.state().position, track.points[track.start_index]);
    }

    #[test]
    fn walls_cost_speed_and_keep_the_car_on_the_road() {
        let track = Arc::new(crate::catalogue::find("oval").unwrap());
        let mut world = World::new(track.clone(), CarParams::default());
        // Flat out and steering hard left from the start: into the left wall of the straight.
        for _ in 0..60 {
            world.advance(Action::new(1.0, 0.0, -1.0), 0.05);
        }
        assert!(
            track.project(world.state().position).lateral > 0.0,
            "left is positive lateral"
        );
        assert!(world.wall_contacts() > 0);
        let lateral = track.project(world.state().position).lateral;
        assert!(
            lateral.abs() <= track.half_width - world.car().half_width + 1e-9,
            "{lateral}"
        );
        let free_speed = {
            let mut free = World::new(track, CarParams::default());
            free.advance(Action::new(1.0, 0.0, 0.0), 3.0);
            free.state().speed
        };
        assert!(
            world.state().speed < free_speed,
            "{} vs {free_speed}",
            world.state().speed
        );
    }

    #[test]
    fn telemetry_reports_the_finish_and_keeps_it() {
        let track = Arc::new(crate::catalogue::find("oval").unwrap());
        let mut world = World::new(track, CarParams::default());
        let pilot = Autopilot::new(&world);
        let lap = pilot.drive_lap(&mut world, 0.05, 120.0);
        assert!(lap.finish_time.is_some());
        let finished = world.telemetry();
        assert!(finished.is_finished());
        world.advance(Action::new(1.0, 0.0, 0.0), 1.0);
        assert_eq!(world.telemetry(), finished);
    }
}
