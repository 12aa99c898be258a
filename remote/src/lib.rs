//! Remote training: workers next to the game stream samples, one trainer (a GPU
//! server) learns from all of them and sends policy weights back, through a NATS server both
//! can reach (`rtrl serve` runs `nats-server`). TLS (rustls), an account and a credential per
//! worker, weights signed by the trainer, typed protobuf messages (`proto/rtrl.proto`), a size
//! limit on every message and a byte limit on the samples' stream.
//!
//! - [`credentials`]: users, tokens and the trainer's signing key; [`server`]: the server's
//!   config (its accounts); [`signing`]: the trainer's signatures.
//! - [`nats`]: subjects and streams, connecting, hello.
//! - [`link`]: how a worker and a trainer reach each other: NATS, or channels in one process
//!   (`rtrl train --live`).
//! - [`worker`]: `rtrl worker`, an env driven with the newest weights it has, its samples
//!   compressed ([`samples`]) and buffered (bounded) while the server is away.
//! - [`trainer`]: `rtrl trainer`, the replay memory rebuilt from the samples, updates, weight
//!   broadcasts ([`weights`]) and checkpoints.

pub mod credentials;
pub mod link;
pub mod nats;
pub mod samples;
pub mod server;
pub mod signing;
#[cfg(feature = "trainer")]
pub mod trainer;
pub mod weights;
pub mod wire;
pub mod worker;

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

pub use credentials::{Credentials, Role, Transport, new_token};
pub use link::WorkerLink;
#[cfg(feature = "trainer")]
pub use link::{TrainerLink, in_process};
pub use samples::{SampleDecoder, SampleEncoder};
#[cfg(feature = "trainer")]
pub use trainer::RemoteTrainer;
pub use worker::{WorkerEvent, WorkerReport, WorkerSettings};

/// The generated protocol types.
#[allow(clippy::all, missing_docs)]
pub mod proto {
    include!(concat!(env!("OUT_DIR"), "/rtrl.remote.v1.rs"));
}

/// The protocol version of every hello, sample batch and weights message; bump it on any
/// change an older peer would misread. (2: NATS instead of rtrl's gRPC relay; 3: evaluation
/// episodes, which carry the weights they were driven with; 4: accounts per worker, weights
/// and hello answers signed by the trainer.)
pub const PROTOCOL: u32 = 4;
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

/// NATS caps a message at 64 MiB.
const NATS_MAX_PAYLOAD: usize = 64 << 20;

/// `[remote]` in the config: addresses, credentials, limits and the workers' batching.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct RemoteConfig {
    /// Where `rtrl serve`'s NATS server listens (host:port).
    pub listen: String,
    /// The server `rtrl trainer` and `rtrl worker` connect to (host:port; the host must be a
    /// name or address in the server's certificate).
    pub server: String,
    /// This peer's credentials file (`rtrl serve --gen-cert` writes one per peer): a worker's
    /// on a worker, the trainer's on the trainer.
    pub credentials: Option<PathBuf>,
    /// `rtrl serve` only: the users file, a line per user it admits.
    pub users: Option<PathBuf>,
    /// The server's certificate (PEM): the server presents it, the others trust it.
    pub cert: Option<PathBuf>,
    /// The server's private key (PEM), `rtrl serve` only.
    pub key: Option<PathBuf>,
    /// `rtrl serve`: the folder of the server's config and JetStream's files.
    pub store: PathBuf,
    /// `rtrl serve`: the NATS server program (Debian's package: `nats-server`).
    pub nats_server: PathBuf,
    /// The largest message the server accepts (bytes, at most NATS's 64 MiB): checked before
    /// it is read.
    pub max_message_bytes: usize,
    /// Sample batches the server holds for the trainer (bytes); past it the oldest are
    /// discarded (the trainer counts them).
    pub queue_bytes: usize,
    /// Connections the server takes at once.
    pub max_connections: usize,
    /// Connections each account (the trainer's, each worker's) takes at once: no worker's
    /// credential can take every slot.
    pub max_connections_per_account: usize,
    /// Seconds a new connection has to finish TLS and authenticate before it is closed.
    pub auth_timeout: f64,
    /// Seconds a write to a client may take before the server closes it (a stalled reader).
    pub write_deadline: f64,
    /// Steps a worker keeps while the server is away; past it the oldest are dropped.
    pub worker_buffer_steps: usize,
    /// A worker sends its samples every this many steps, at each episode end, and at least
    /// every `batch_seconds`.
    pub batch_steps: usize,
    pub batch_seconds: f64,
    /// Updates between two weight broadcasts of the trainer.
    pub publish_every: usize,
    /// When a worker swaps to weights that arrived.
    pub swap: Swap,
    /// Every this many episodes a worker drives an evaluation episode: the deterministic actor
    /// it has, unchanged for the whole episode, its weights sent back with the episode; the
    /// trainer keeps the best evaluated actor as the run's policy (0: no evaluations, the
    /// policy is the latest actor). Evaluation steps are learnt from like any other.
    pub evaluate_every: u64,
    /// Reconnection waits: from `backoff_initial` seconds, doubled up to `backoff_max`.
    pub backoff_initial: f64,
    pub backoff_max: f64,
}

impl Default for RemoteConfig {
    fn default() -> Self {
        Self {
            listen: "0.0.0.0:4222".into(),
            server: "localhost:4222".into(),
            credentials: None,
            users: None,
            cert: None,
            key: None,
            store: "rtrl-serve".into(),
            nats_server: "nats-server".into(),
            max_message_bytes: NATS_MAX_PAYLOAD,
            queue_bytes: 256 << 20,
            max_connections: 1024,
            max_connections_per_account: 64,
            auth_timeout: 2.0,
            write_deadline: 10.0,
            worker_buffer_steps: 100_000,
            batch_steps: 100,
            batch_seconds: 0.5,
            publish_every: 200,
            swap: Swap::Episode,
            evaluate_every: 5,
            backoff_initial: 0.2,
            backoff_max: 5.0,
        }
    }
}

impl RemoteConfig {
    pub fn validate(&self) -> Result<(), RemoteError> {
        if self.max_message_bytes < 1024
            || self.max_message_bytes > NATS_MAX_PAYLOAD
            || self.queue_bytes < self.max_message_bytes
            || self.queue_bytes > i64::MAX as usize
        {
            return Err(RemoteError::Setup(format!(
                "[remote] max_message_bytes = {} must lie in [1024, 64 MiB] and queue_bytes = {} \
                 be at least as large",
                self.max_message_bytes, self.queue_bytes
            )));
        }
        if self.worker_buffer_steps == 0
            || self.batch_steps == 0
            || self.publish_every == 0
            || self.max_connections == 0
            || self.max_connections_per_account == 0
            || self.max_connections_per_account > self.max_connections
        {
            return Err(RemoteError::Setup(
                "[remote] worker_buffer_steps, batch_steps, publish_every, max_connections and \
                 max_connections_per_account must be positive, the last at most \
                 max_connections"
                    .into(),
            ));
        }
        // An hour at most: a wait past `Duration`'s range panics, and none needs that long.
        let wait = |x: f64| x > 0.0 && x <= 3600.0;
        let waits_valid = wait(self.batch_seconds)
            && wait(self.backoff_initial)
            && wait(self.backoff_max)
            && self.backoff_max >= self.backoff_initial
            && wait(self.auth_timeout)
            && wait(self.write_deadline);
        if !waits_valid {
            return Err(RemoteError::Setup(format!(
                "[remote] batch_seconds = {:?}, backoff_initial = {:?}, backoff_max = {:?}, \
                 auth_timeout = {:?} and write_deadline = {:?} must lie in (0, 3600] seconds, \
                 backoff_max at least backoff_initial",
                self.batch_seconds,
                self.backoff_initial,
                self.backoff_max,
                self.auth_timeout,
                self.write_deadline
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
    #[error(
        "the server at {address} refused {role} {user:?} (its token is not in the server's \
         users file: revoked, or credentials of another set-up)"
    )]
    Unauthenticated {
        address: String,
        role: Role,
        user: String,
    },
    #[error(
        "protocol mismatch: this rtrl {ours_version} speaks protocol {ours}, the trainer \
         (rtrl {theirs_version}) {theirs}: run the same rtrl version on every machine"
    )]
    Version {
        ours: u32,
        ours_version: String,
        theirs: u32,
        theirs_version: String,
    },
    #[error("the trainer's weights do not fit this worker: {0}")]
    Shape(String),
    #[error("a sample batch does not decode: {0}")]
    Samples(String),
    #[error("weights do not decode: {0}")]
    Weights(String),
    #[error("the server at {address} cannot be reached: {reason}")]
    Unreachable { address: String, reason: String },
    #[error(transparent)]
    Env(#[from] env::EnvError),
    #[cfg(feature = "trainer")]
    #[error(transparent)]
    Train(#[from] learn::TrainError),
    #[cfg(feature = "trainer")]
    #[error(transparent)]
    Checkpoint(#[from] learn::CheckpointError),
}

/// A peer's string as logs and messages show it: at most 64 characters, control characters
/// escaped, so that no peer can flood a log or forge its lines.
pub fn truncated(text: &str) -> String {
    const SHOWN: usize = 64;
    let mut shown: String = text
        .chars()
        .take(SHOWN)
        .flat_map(char::escape_debug)
        .collect();
    if text.chars().nth(SHOWN).is_some() {
        shown.push('…');
    }
    shown
}

impl RemoteError {
    /// Worth trying again later (the server is away), not a refusal.
    pub fn is_transient(&self) -> bool {
        matches!(self, RemoteError::Unreachable { .. })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn peer_strings_in_logs_are_cut_to_64_characters_and_escaped() {
        assert_eq!(truncated("w1"), "w1");
        let long = truncated(&"x".repeat(10_000));
        assert_eq!(long.chars().count(), 65, "64 and the ellipsis");
        assert_eq!(truncated("a\nforged log line"), "a\\nforged log line");
    }
}
