//! How well the car does: the telemetry feed, reference paths and the progress reward.
//!
//! It reads the OpenPlanet protocol (11 little-endian f32 per game frame, docs/architecture.md),
//! records and resamples demonstration laps, and turns progress along such a lap into a reward
//! with the episode-end rules. It links no libtorch and type-checks for Windows.

pub mod client;
pub mod path;
pub mod progress;
pub mod telemetry;

pub use client::{Received, TelemetryClient, TelemetryError};
pub use path::{PathError, ReferencePath};
pub use progress::{EpisodeEnd, ProgressReward, RewardBreakdown, RewardConfig};
pub use telemetry::Telemetry;
