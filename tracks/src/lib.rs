//! The synthetic racing world rtrl trains and is tested in by default.
//!
//! Tracks with black border walls, a deterministic car model, a driver's-view renderer drawn
//! like the game, the `rtrl-sim` window and its telemetry server speaking the same protocol as
//! the game's plugin. It links no libtorch and type-checks for Windows.

pub mod autopilot;
pub mod car;
pub mod catalogue;
pub mod drawing;
pub mod game;
pub mod generator;
pub mod profile;
pub mod render;
pub mod server;
pub mod track;
pub mod world;

pub use autopilot::Autopilot;
pub use car::{CarParams, CarState};
pub use catalogue::find;
pub use track::{Track, TrackError, TrackSpec};
pub use world::{StartSpread, World};
