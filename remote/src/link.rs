//! How a worker and a trainer reach each other: through a NATS server (`rtrl worker`,
//! `rtrl trainer`), or through channels when both run in one process (`rtrl train --live`: no
//! broker, no sockets, no serialisation beyond the samples' own compression).

use std::sync::Arc;

use tokio::sync::{mpsc, watch};

use super::credentials::Credentials;
use super::proto::{SampleBatch, Weights};

/// A worker's way to its trainer.
pub enum WorkerLink {
    /// Through the NATS server at `server` (host:port).
    Nats {
        server: String,
        credentials: Box<Credentials>,
    },
    InProcess(InProcessWorker),
}

/// A trainer's way to its workers.
#[cfg(feature = "trainer")]
pub enum TrainerLink {
    /// Through the NATS server at `server` (host:port).
    Nats {
        server: String,
        credentials: Box<Credentials>,
    },
    InProcess(InProcessTrainer),
}

/// The worker's end of an in-process link: its batches go into a bounded channel (a full one
/// holds them in the worker's outbox), the newest weights come from a watch.
pub struct InProcessWorker {
    pub(crate) samples: mpsc::Sender<SampleBatch>,
    pub(crate) weights: watch::Receiver<Option<Arc<Weights>>>,
}

/// The trainer's end of an in-process link.
#[cfg(feature = "trainer")]
pub struct InProcessTrainer {
    pub(crate) samples: mpsc::Receiver<SampleBatch>,
    pub(crate) weights: watch::Sender<Option<Arc<Weights>>>,
}

/// A worker and a trainer in one process; `batches` sample batches wait between them at most.
#[cfg(feature = "trainer")]
pub fn in_process(batches: usize) -> (WorkerLink, TrainerLink) {
    let (samples, received) = mpsc::channel(batches.max(1));
    let (weights, watched) = watch::channel(None);
    (
        WorkerLink::InProcess(InProcessWorker {
            samples,
            weights: watched,
        }),
        TrainerLink::InProcess(InProcessTrainer {
            samples: received,
            weights,
        }),
    )
}
