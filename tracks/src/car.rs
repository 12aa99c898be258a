//! The car: a bicycle model with engine, drag, brakes, a steering rate limit, a lateral grip
//! limit (understeer past it) and walls that cost speed. Advanced in fixed physics steps.

use control::Action;

use crate::track::Track;

/// Everything that makes one car different from another. Units: metres, seconds, radians.
#[derive(Clone, Debug, PartialEq)]
pub struct CarParams {
    /// Distance between the axles.
    pub wheelbase: f64,
    /// Front-wheel angle at full lock, standing still.
    pub max_steer: f64,
    /// Speed at which the full-lock angle has halved (speed-sensitive steering).
    pub steer_falloff_speed: f64,
    /// How fast the front wheels turn, radians per second.
    pub steer_rate: f64,
    /// Engine acceleration at low speed (traction-limited), m/s².
    pub launch_accel: f64,
    /// Engine power per unit mass (accel = power / speed above the traction limit), W/kg.
    pub power_per_mass: f64,
    /// Aerodynamic drag: deceleration = drag · v², 1/m.
    pub drag: f64,
    /// Rolling resistance, m/s².
    pub rolling: f64,
    /// Deceleration at full brake, m/s².
    pub brake_decel: f64,
    /// Top speed in reverse, m/s.
    pub reverse_speed: f64,
    /// The most lateral acceleration the tyres give, m/s²; past it the car understeers.
    pub lateral_grip: f64,
    /// Half of the car's width: how close to a wall its centre can come.
    pub half_width: f64,
    /// Fraction of the speed along a wall that survives a contact.
    pub wall_friction: f64,
    /// Upper speed of gears 1 to 5, m/s.
    pub gear_top_speeds: [f64; 5],
    pub idle_rpm: f64,
    pub max_rpm: f64,
}

impl Default for CarParams {
    /// A stadium car: 0–100 km/h in about 2.6 s, about 290 km/h flat out, 2 g of grip.
    fn default() -> Self {
        Self {
            wheelbase: 2.6,
            max_steer: 0.55,
            steer_falloff_speed: 25.0,
            steer_rate: 3.0,
            launch_accel: 11.0,
            power_per_mass: 800.0,
            drag: 0.00156,
            rolling: 0.25,
            brake_decel: 20.0,
            reverse_speed: 8.0,
            lateral_grip: 20.0,
            half_width: 1.0,
            wall_friction: 0.85,
            gear_top_speeds: [15.0, 27.0, 40.0, 56.0, 82.0],
            idle_rpm: 1500.0,
            max_rpm: 11000.0,
        }
    }
}

impl CarParams {
    /// Front-wheel angle at full lock at `speed`.
    pub fn steer_limit(&self, speed: f64) -> f64 {
        self.max_steer / (1.0 + speed.abs() / self.steer_falloff_speed)
    }

    /// Engine acceleration at full throttle, before drag.
    pub fn engine_accel(&self, speed: f64) -> f64 {
        self.launch_accel
            .min(self.power_per_mass / speed.abs().max(1e-3))
    }

    /// Net acceleration at full throttle on a straight: engine − drag − rolling.
    pub fn full_throttle_accel(&self, speed: f64) -> f64 {
        self.engine_accel(speed) - self.drag * speed * speed - self.rolling
    }
}

/// Where the car is and what it is doing.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CarState {
    pub position: [f64; 2],
    /// Radians from +x, counter-clockwise.
    pub heading: f64,
    /// Signed speed along the heading, m/s (negative in reverse).
    pub speed: f64,
    /// Current front-wheel angle (positive turns left, counter-clockwise).
    pub steer_angle: f64,
    /// Centreline segment the car was last closest to (the search hint).
    pub track_index: usize,
    /// Arc length of the closest centreline point.
    pub track_s: f64,
    /// Whether the last physics step touched a wall.
    pub wall_contact: bool,
}

impl CarState {
    /// Standing on the start line, facing down the track.
    pub fn at_start(track: &Track) -> Self {
        Self {
            position: track.points[track.start_index],
            heading: track.headings[track.start_index],
            speed: 0.0,
            steer_angle: 0.0,
            track_index: track.start_index,
            track_s: track.start_s(),
            wall_contact: false,
        }
    }

    /// Gear 1–5 by speed (0 in reverse).
    pub fn gear(&self, params: &CarParams) -> usize {
        if self.speed < -0.1 {
            return 0;
        }
        1 + params
            .gear_top_speeds
            .iter()
            .take(4)
            .filter(|&&top| self.speed > top)
            .count()
    }

    /// Engine speed: idle to max across the speed band of the current gear.
    pub fn rpm(&self, params: &CarParams) -> f64 {
        let gear = self.gear(params).max(1);
        let low = if gear == 1 {
            0.0
        } else {
            params.gear_top_speeds[gear - 2] * 0.7
        };
        let high = params.gear_top_speeds[gear - 1];
        let fraction = ((self.speed.abs() - low) / (high - low)).clamp(0.0, 1.0);
        params.idle_rpm + fraction * (params.max_rpm - params.idle_rpm)
    }

    /// Advances the car by `dt` seconds under `action` on `track`.
    pub fn step(&mut self, params: &CarParams, track: &Track, action: Action, dt: f64) {
        // Steering: move the wheels towards the commanded angle at the rate limit.
        // A positive steer input turns right: a negative (clockwise) wheel angle.
        let target = -f64::from(action.steer).clamp(-1.0, 1.0) * params.steer_limit(self.speed);
        let max_change = params.steer_rate * dt;
        self.steer_angle += (target - self.steer_angle).clamp(-max_change, max_change);

        // Longitudinal: engine, brakes (reverse once stopped), drag and rolling resistance.
        let (throttle, braking) = (f64::from(action.throttle()), f64::from(action.braking()));
        let mut accel = throttle * params.engine_accel(self.speed);
        if braking > 0.0 && self.speed > 0.5 {
            accel -= braking * params.brake_decel;
        } else if braking > throttle && self.speed > -params.reverse_speed {
            accel -= braking * params.launch_accel * 0.5;
        }
        // Drag and rolling resistance slow the car but never turn it around.
        let resisted = params.drag * self.speed * self.speed + params.rolling;
        let free = self.speed + accel * dt;
        self.speed = if free.abs() <= resisted * dt {
            0.0
        } else {
            free - free.signum() * resisted * dt
        };

        // Yaw rate of the kinematic bicycle, capped by the grip limit (understeer): the lateral
        // acceleration v·r may not exceed the grip; the excess scrubs speed.
        let kinematic_yaw = self.speed * self.steer_angle.tan() / params.wheelbase;
        let lateral = (self.speed * kinematic_yaw).abs();
        let yaw_rate = if lateral > params.lateral_grip {
            self.speed -= self.speed.signum() * 0.25 * (lateral - params.lateral_grip) * dt;
            kinematic_yaw * params.lateral_grip / lateral
        } else {
            kinematic_yaw
        };
        self.heading += yaw_rate * dt;
        self.position[0] += self.speed * self.heading.cos() * dt;
        self.position[1] += self.speed * self.heading.sin() * dt;
        self.collide(params, track);
    }

    /// Keeps the car inside the walls: a car past the wall is put back against it, loses the
    /// speed it had into the wall and a friction share of the rest, and turns along it.
    fn collide(&mut self, params: &CarParams, track: &Track) {
        let near = track.project_near(self.position, self.track_index, 8);
        self.track_index = near.index;
        self.track_s = near.s;
        let distance = near.offset[0].hypot(near.offset[1]);
        let limit = track.half_width - params.half_width;
        self.wall_contact = distance > limit;
        if !self.wall_contact {
            return;
        }
        let normal = [near.offset[0] / distance, near.offset[1] / distance];
        self.position[0] -= normal[0] * (distance - limit);
        self.position[1] -= normal[1] * (distance - limit);
        let velocity = [
            self.speed * self.heading.cos(),
            self.speed * self.heading.sin(),
        ];
        let into_wall = velocity[0] * normal[0] + velocity[1] * normal[1];
        if into_wall <= 0.0 {
            return;
        }
        let along = [
            velocity[0] - into_wall * normal[0],
            velocity[1] - into_wall * normal[1],
        ];
        let along_speed = along[0].hypot(along[1]);
        self.speed = self.speed.signum() * along_speed * params.wall_friction;
        if along_speed > 1.0 {
            let direction = if self.speed >= 0.0 {
                along[1].atan2(along[0])
            } else {
                (-along[1]).atan2(-along[0])
            };
            let turn = (direction - self.heading + std::f64::consts::PI)
                .rem_euclid(2.0 * std::f64::consts::PI)
                - std::f64::consts::PI;
            self.heading += 0.5 * turn;
        }
    }
}
