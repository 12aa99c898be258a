//! The OpenPlanet telemetry frame: 11 little-endian f32 per game frame, no header.
//!
//! Two plugins speak it, in two speed units. The reference system's plugin sends the game's
//! `Speed` as it is, in m/s, in the plain frame; rtrl's plugin sends km/h, in its extended
//! frame (it sends plain frames only to clients that do not ask for extended ones, and then
//! in m/s too). [`Telemetry`] is always in km/h: the plain frame's speed is converted on the
//! way in and out, so the policy sees the same speed from either plugin.

/// Bytes in one frame of the plain protocol.
pub const FRAME_BYTES: usize = 44;

/// km/h per m/s: the plain frame's speed unit against [`Telemetry::speed`]'s.
const KMH_PER_MS: f32 = 3.6;

/// rtrl's extended frame: `RTRL`, a little-endian u32 version (1), the 11 floats, and the
/// game time in milliseconds as a little-endian u32: 56 bytes. A plugin sends it instead of
/// the plain frame once a client has written [`EXTENDED_REQUEST`] after connecting; plain
/// plugins ignore the request and keep sending 44-byte frames (whose first four bytes, a
/// speed, are never `RTRL`).
pub const EXTENDED_MAGIC: [u8; 4] = *b"RTRL";
pub const EXTENDED_VERSION: u32 = 1;
pub const EXTENDED_BYTES: usize = 56;
/// What a client writes to ask for extended frames: the magic and the version.
pub const EXTENDED_REQUEST: [u8; 8] = [b'R', b'T', b'R', b'L', 1, 0, 0, 0];

/// One game frame of telemetry, in the order the plugin writes it.
///
/// Units: speed in km/h (whichever frame it came in), distance driven and position in metres with `y` up
/// (so the ground plane is `x`, `z`), steer in [-1, 1], gas in [0, 1], brake and finished 0 or 1,
/// gear 0 (reverse/neutral) to 5, rpm.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Telemetry {
    pub speed: f32,
    pub distance: f32,
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub steer: f32,
    pub gas: f32,
    pub brake: f32,
    pub finished: f32,
    pub gear: f32,
    pub rpm: f32,
}

impl Telemetry {
    /// The plain frame, as the reference plugin sends it: speed in m/s.
    pub fn to_plain_bytes(&self) -> [u8; FRAME_BYTES] {
        Self {
            speed: self.speed / KMH_PER_MS,
            ..*self
        }
        .float_bytes()
    }

    /// Telemetry of a plain frame, whose speed is in m/s.
    pub fn from_plain_bytes(bytes: &[u8; FRAME_BYTES]) -> Self {
        let frame = Self::from_float_bytes(bytes);
        Self {
            speed: frame.speed * KMH_PER_MS,
            ..frame
        }
    }

    /// The 11 floats as they are, speed in km/h (the body of an extended frame).
    fn float_bytes(&self) -> [u8; FRAME_BYTES] {
        let mut bytes = [0; FRAME_BYTES];
        for (chunk, value) in bytes.chunks_exact_mut(4).zip(self.to_array()) {
            chunk.copy_from_slice(&value.to_le_bytes());
        }
        bytes
    }

    fn from_float_bytes(bytes: &[u8; FRAME_BYTES]) -> Self {
        let mut values = [0.0; 11];
        for (value, chunk) in values.iter_mut().zip(bytes.chunks_exact(4)) {
            *value = f32::from_le_bytes(chunk.try_into().expect("4-byte chunk"));
        }
        Self::from_array(values)
    }

    /// The extended frame of this telemetry at `game_time_ms`: speed in km/h.
    pub fn to_extended_bytes(&self, game_time_ms: u32) -> [u8; EXTENDED_BYTES] {
        let mut bytes = [0; EXTENDED_BYTES];
        bytes[..4].copy_from_slice(&EXTENDED_MAGIC);
        bytes[4..8].copy_from_slice(&EXTENDED_VERSION.to_le_bytes());
        bytes[8..52].copy_from_slice(&self.float_bytes());
        bytes[52..].copy_from_slice(&game_time_ms.to_le_bytes());
        bytes
    }

    /// Telemetry and game time of an extended frame; `None` when the magic or version is not
    /// rtrl's (the stream is out of step).
    pub fn from_extended_bytes(bytes: &[u8; EXTENDED_BYTES]) -> Option<(Self, u32)> {
        let version = u32::from_le_bytes(bytes[4..8].try_into().expect("4 bytes"));
        if bytes[..4] != EXTENDED_MAGIC || version != EXTENDED_VERSION {
            return None;
        }
        let floats: &[u8; FRAME_BYTES] = bytes[8..52].try_into().expect("44 bytes");
        let game_time = u32::from_le_bytes(bytes[52..].try_into().expect("4 bytes"));
        Some((Self::from_float_bytes(floats), game_time))
    }

    pub fn to_array(&self) -> [f32; 11] {
        [
            self.speed,
            self.distance,
            self.x,
            self.y,
            self.z,
            self.steer,
            self.gas,
            self.brake,
            self.finished,
            self.gear,
            self.rpm,
        ]
    }

    pub fn from_array(v: [f32; 11]) -> Self {
        let [
            speed,
            distance,
            x,
            y,
            z,
            steer,
            gas,
            brake,
            finished,
            gear,
            rpm,
        ] = v;
        Self {
            speed,
            distance,
            x,
            y,
            z,
            steer,
            gas,
            brake,
            finished,
            gear,
            rpm,
        }
    }

    /// The farthest a position may lie from the origin, metres: a TrackMania stadium is
    /// 1.5 km across, a synthetic track a few hundred metres.
    pub const MAX_POSITION: f32 = 100_000.0;
    /// The fastest a car may go, km/h.
    pub const MAX_SPEED: f32 = 5_000.0;

    /// Why this frame cannot come from a car: a value not finite, a position or speed far
    /// beyond any map, controls outside their ranges. `None` for a plausible frame.
    pub fn implausible(&self) -> Option<String> {
        let names = [
            "speed", "distance", "x", "y", "z", "steer", "gas", "brake", "finished", "gear", "rpm",
        ];
        if let Some((name, value)) = names
            .iter()
            .zip(self.to_array())
            .find(|(_, value)| !value.is_finite())
        {
            return Some(format!("{name} = {value} is not a finite number"));
        }
        let beyond = |value: f32, limit: f32| value.abs() > limit;
        let position = [("x", self.x), ("y", self.y), ("z", self.z)];
        if let Some((name, value)) = position
            .into_iter()
            .find(|&(_, v)| beyond(v, Self::MAX_POSITION))
        {
            return Some(format!(
                "{name} = {value} m lies beyond ±{} m",
                Self::MAX_POSITION
            ));
        }
        if beyond(self.speed, Self::MAX_SPEED) {
            return Some(format!(
                "speed = {} km/h is beyond ±{} km/h",
                self.speed,
                Self::MAX_SPEED
            ));
        }
        let controls = [("steer", self.steer, -1.0), ("gas", self.gas, 0.0)];
        let unit = controls
            .into_iter()
            .chain([("brake", self.brake, 0.0), ("finished", self.finished, 0.0)])
            // A hundredth of slack for a game's rounding.
            .find(|&(_, v, low)| !(low - 0.01..=1.01).contains(&v));
        unit.map(|(name, value, low)| format!("{name} = {value} lies outside [{low}, 1]"))
    }

    pub fn is_finished(&self) -> bool {
        self.finished >= 0.5
    }

    /// The car's position `[x, y, z]`, metres, as the reward's path stores it.
    pub fn position(&self) -> [f64; 3] {
        [f64::from(self.x), f64::from(self.y), f64::from(self.z)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_round_trips_in_plugin_order() {
        let frame = Telemetry::from_array(std::array::from_fn(|i| i as f32 * 1.5 + 3.6));
        let bytes = frame.to_plain_bytes();
        assert_eq!(&bytes[0..4], &1.0f32.to_le_bytes(), "3.6 km/h is 1 m/s");
        assert_eq!(&bytes[4..8], &frame.distance.to_le_bytes());
        assert_eq!(&bytes[40..44], &frame.rpm.to_le_bytes());
        assert_eq!(Telemetry::from_plain_bytes(&bytes), frame);
        let extended = frame.to_extended_bytes(123_456);
        assert_eq!(&extended[8..12], &3.6f32.to_le_bytes(), "km/h as it is");
        assert_eq!(
            Telemetry::from_extended_bytes(&extended),
            Some((frame, 123_456))
        );
        let mut shifted = extended;
        shifted[0] = b'X';
        assert_eq!(Telemetry::from_extended_bytes(&shifted), None);
    }

    /// What the reference plugin sends (`api.Speed`, m/s) and what rtrl's sends (`Speed × 3.6`)
    /// give the same speed.
    #[test]
    fn both_plugins_give_the_speed_in_km_h() {
        let metres_per_second = 25.0f32;
        let mut reference = [0u8; FRAME_BYTES];
        reference[..4].copy_from_slice(&metres_per_second.to_le_bytes());
        let mut rtrl = [0u8; EXTENDED_BYTES];
        rtrl[..4].copy_from_slice(&EXTENDED_MAGIC);
        rtrl[4..8].copy_from_slice(&EXTENDED_VERSION.to_le_bytes());
        rtrl[8..12].copy_from_slice(&(metres_per_second * 3.6).to_le_bytes());
        let from_reference = Telemetry::from_plain_bytes(&reference).speed;
        let (from_rtrl, _) = Telemetry::from_extended_bytes(&rtrl).unwrap();
        assert_eq!(from_reference, 90.0);
        assert_eq!(from_rtrl.speed, 90.0);
    }
}
