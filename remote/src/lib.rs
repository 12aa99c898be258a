//! Remote training: workers next to the game stream samples, one trainer (a GPU
//! server) learns from all of them and sends policy weights back, through a relay both can
//! reach. gRPC (tonic) over TLS (rustls), a shared token on every call, typed protobuf messages
//! (`proto/rtrl.proto`), a size limit on every message and a byte limit on every queue.
//!
//! - [`relay`]: `rtrl serve`, the relay: a bounded queue of sample batches and the newest
//!   weights.
//! - [`worker`]: `rtrl worker`, an env driven with the newest weights it has, its samples
//!   compressed ([`samples`]) and buffered (bounded) while the relay is away.
//! - [`trainer`]: `rtrl trainer`, the replay memory rebuilt from the samples, updates, weight
//!   broadcasts ([`weights`]) and checkpoints.
//! - [`connection`]: credentials, TLS, the token, reconnecting with backoff.

pub mod connection;
pub mod relay;
pub mod samples;
#[cfg(feature = "trainer")]
pub mod trainer;
pub mod weights;
pub mod worker;

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

pub use connection::{Credentials, Transport, generate_certificate, new_token};
pub use relay::{Relay, RelayHandle};
pub use samples::{SampleDecoder, SampleEncoder};
#[cfg(feature = "trainer")]
pub use trainer::RemoteTrainer;
pub use worker::{WorkerEvent, WorkerReport, WorkerSettings};

/// The generated protocol types and gRPC stubs.
#[allow(clippy::all, missing_docs)]
pub mod proto {
    tonic::include_proto!("rtrl.remote.v1");
}

/// The protocol version every peer sends in its hello; bump it on any change an older peer
/// would misread.
pub const PROTOCOL: u32 = 1;
/// This build's version, for messages.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

/// When a worker starts driving with weights that arrived.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Swap {
    /// At the next episode start: an episode is driven by one policy.
    #[default]
    Episode,
    /// At the next step.
    Immediate,
}

/// `[remote]` in the config: addresses, credentials, limits and the workers' batching.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct RemoteConfig {
    /// Where `rtrl serve` listens.
    pub listen: String,
    /// The relay `rtrl trainer` and `rtrl worker` connect to (host:port; the host must be a
    /// name or address in the relay's certificate).
    pub relay: String,
    /// The file holding the shared token (one line); `RTRL_TOKEN` in the environment wins.
    pub token_file: Option<PathBuf>,
    /// The relay's certificate (PEM): the relay presents it, the others trust it.
    pub cert: Option<PathBuf>,
    /// The relay's private key (PEM), `rtrl serve` only.
    pub key: Option<PathBuf>,
    /// The largest message any peer accepts (bytes): checked before it is read.
    pub max_message_bytes: usize,
    /// Sample batches the relay holds for the trainer (bytes); past it the oldest are dropped.
    pub relay_queue_bytes: usize,
    /// Steps a worker keeps while the relay is away; past it the oldest are dropped.
    pub worker_buffer_steps: usize,
    /// A worker sends its samples every this many steps, at each episode end, and at least
    /// every `batch_seconds`.
    pub batch_steps: usize,
    pub batch_seconds: f64,
    /// Updates between two weight broadcasts of the trainer.
    pub publish_every: usize,
    /// When a worker swaps to weights that arrived.
    pub swap: Swap,
    /// Reconnection waits: from `backoff_initial` seconds, doubled up to `backoff_max`.
    pub backoff_initial: f64,
    pub backoff_max: f64,
}

impl Default for RemoteConfig {
    fn default() -> Self {
        Self {
            listen: "0.0.0.0:7700".into(),
            relay: "localhost:7700".into(),
            token_file: None,
            cert: None,
            key: None,
            max_message_bytes: 64 << 20,
            relay_queue_bytes: 256 << 20,
            worker_buffer_steps: 100_000,
            batch_steps: 100,
            batch_seconds: 0.5,
            publish_every: 200,
            swap: Swap::Episode,
            backoff_initial: 0.2,
            backoff_max: 5.0,
        }
    }
}

impl RemoteConfig {
    pub fn validate(&self) -> Result<(), RemoteError> {
        if self.max_message_bytes < 1024 || self.relay_queue_bytes < self.max_message_bytes {
            return Err(RemoteError::Setup(format!(
                "[remote] max_message_bytes = {} must be ≥ 1024 and relay_queue_bytes = {} at \
                 least as large",
                self.max_message_bytes, self.relay_queue_bytes
            )));
        }
        if self.worker_buffer_steps == 0 || self.batch_steps == 0 || self.publish_every == 0 {
            return Err(RemoteError::Setup(
                "[remote] worker_buffer_steps, batch_steps and publish_every must be positive"
                    .into(),
            ));
        }
        // An hour at most: a wait past `Duration`'s range panics, and none needs that long.
        let wait = |x: f64| x > 0.0 && x <= 3600.0;
        let waits_valid = wait(self.batch_seconds)
            && wait(self.backoff_initial)
            && wait(self.backoff_max)
            && self.backoff_max >= self.backoff_initial;
        if !waits_valid {
            return Err(RemoteError::Setup(format!(
                "[remote] batch_seconds = {:?}, backoff_initial = {:?} and backoff_max = {:?} must lie \
                 in (0, 3600] seconds, backoff_max at least backoff_initial",
                self.batch_seconds, self.backoff_initial, self.backoff_max
            )));
        }
        Ok(())
    }
}

/// What remote training fails with.
#[derive(Debug, thiserror::Error)]
pub enum RemoteError {
    #[error("{0}")]
    Setup(String),
    #[error("cannot read {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("the relay at {address} refused this client's token (check token_file / RTRL_TOKEN)")]
    Unauthenticated { address: String },
    #[error(
        "protocol mismatch: this rtrl {ours_version} speaks protocol {ours}, the relay \
         (rtrl {theirs_version}) {theirs}: run the same rtrl version on every machine"
    )]
    Version {
        ours: u32,
        ours_version: String,
        theirs: u32,
        theirs_version: String,
    },
    #[error("the relay's weights do not fit this worker: {0}")]
    Shape(String),
    #[error("a sample batch does not decode: {0}")]
    Samples(String),
    #[error("weights do not decode: {0}")]
    Weights(String),
    #[error("relay call failed: {0}")]
    Call(#[from] tonic::Status),
    #[error("the relay at {address} cannot be reached: {reason}")]
    Unreachable { address: String, reason: String },
    #[error("serving on {address}: {reason}")]
    Serve { address: String, reason: String },
    #[error(transparent)]
    Env(#[from] env::EnvError),
    #[cfg(feature = "trainer")]
    #[error(transparent)]
    Train(#[from] learn::TrainError),
    #[cfg(feature = "trainer")]
    #[error(transparent)]
    Checkpoint(#[from] learn::CheckpointError),
}
