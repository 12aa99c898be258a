//! The synthetic world as a turn-based simulation: reset, advance by a time step under an
//! action, read telemetry, render. No allocation per step.

use std::sync::Arc;

use control::Action;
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
        }
    }

    /// Back on the start line, standing still (a respawn).
    pub fn reset(&mut self) {
        *self = Self::new(self.track.clone(), self.car.clone());
    }

    /// Advances `duration` seconds (rounded to whole physics steps) under `action`. After the
    /// finish the world stays as it was at the finish.
    pub fn advance(&mut self, action: Action, duration: f64) {
        let steps = (duration / PHYSICS_DT).round().max(1.0) as usize;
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

    /// What the game's plugin would send now (DESIGN.md §6): km/h, metres, `y` up.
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
