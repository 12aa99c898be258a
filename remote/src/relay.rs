//! `rtrl serve`: the relay between workers and the trainer. It keeps a byte-bounded queue of
//! sample batches (the oldest dropped, and counted, past the bound) and the newest weights,
//! which every worker that watches gets at once — late joiners included. It never looks inside
//! a batch beyond its size: the trainer checks them.

use std::collections::VecDeque;
use std::future::Future;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use prost::Message;
use tokio::net::TcpListener;
use tokio::sync::{Notify, mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::server::TcpIncoming;
use tonic::transport::{Identity, Server, ServerTlsConfig};
use tonic::{Request, Response, Status};

use super::connection::{Credentials, Transport, check_insecure};
use super::proto::relay_server::{self, RelayServer};
use super::proto::{
    HelloReply, HelloRequest, PublishReply, PullRequest, PushReply, RelayStats, SampleBatch,
    StatsRequest, WatchRequest, Weights,
};
use super::{PROTOCOL, RemoteConfig, RemoteError, VERSION};

#[derive(Default)]
struct Counters {
    batches_in: AtomicU64,
    steps_in: AtomicU64,
    batches_out: AtomicU64,
    dropped_batches: AtomicU64,
    weights_sent: AtomicU64,
    rejected_calls: AtomicU64,
    workers_watching: AtomicU32,
    trainers_pulling: AtomicU32,
}

#[derive(Default)]
struct Queue {
    batches: VecDeque<(SampleBatch, usize)>,
    bytes: usize,
}

struct Shared {
    queue: Mutex<Queue>,
    arrived: Notify,
    queue_bytes: usize,
    weights: watch::Sender<Option<Arc<Weights>>>,
    counters: Counters,
}

impl Shared {
    fn enqueue(&self, batch: SampleBatch) {
        let bytes = batch.encoded_len();
        let mut queue = self.queue.lock().expect("queue lock");
        while queue.bytes + bytes > self.queue_bytes {
            let Some((dropped, size)) = queue.batches.pop_front() else {
                break;
            };
            queue.bytes -= size;
            let total = self
                .counters
                .dropped_batches
                .fetch_add(1, Ordering::Relaxed)
                + 1;
            tracing::warn!(
                worker = dropped.worker,
                sequence = dropped.sequence,
                total,
                "the trainer is behind: dropped the oldest sample batch"
            );
        }
        queue.bytes += bytes;
        queue.batches.push_back((batch, bytes));
        drop(queue);
        self.arrived.notify_one();
    }

    fn requeue(&self, batch: SampleBatch) {
        let bytes = batch.encoded_len();
        let mut queue = self.queue.lock().expect("queue lock");
        queue.bytes += bytes;
        queue.batches.push_front((batch, bytes));
    }

    async fn next_batch(&self) -> SampleBatch {
        loop {
            let notified = self.arrived.notified();
            if let Some((batch, bytes)) = {
                let mut queue = self.queue.lock().expect("queue lock");
                queue
                    .batches
                    .pop_front()
                    .inspect(|(_, bytes)| queue.bytes -= bytes)
            } {
                let _ = bytes;
                return batch;
            }
            notified.await;
        }
    }
}

/// Counts a live stream while it lasts.
struct Gauge<'a>(&'a AtomicU32);

impl<'a> Gauge<'a> {
    fn new(counter: &'a AtomicU32) -> Self {
        counter.fetch_add(1, Ordering::Relaxed);
        Self(counter)
    }
}

impl Drop for Gauge<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

/// The relay service.
#[derive(Clone)]
pub struct Relay {
    shared: Arc<Shared>,
}

impl Relay {
    pub fn new(config: &RemoteConfig) -> Self {
        Self {
            shared: Arc::new(Shared {
                queue: Mutex::default(),
                arrived: Notify::new(),
                queue_bytes: config.relay_queue_bytes,
                weights: watch::channel(None).0,
                counters: Counters::default(),
            }),
        }
    }

    pub fn stats(&self) -> RelayStats {
        let c = &self.shared.counters;
        let queue = self.shared.queue.lock().expect("queue lock");
        RelayStats {
            batches_in: c.batches_in.load(Ordering::Relaxed),
            steps_in: c.steps_in.load(Ordering::Relaxed),
            batches_out: c.batches_out.load(Ordering::Relaxed),
            dropped_batches: c.dropped_batches.load(Ordering::Relaxed),
            queued_batches: queue.batches.len() as u64,
            queued_bytes: queue.bytes as u64,
            weights_version: self
                .shared
                .weights
                .borrow()
                .as_ref()
                .map_or(0, |w| w.version),
            weights_sent: c.weights_sent.load(Ordering::Relaxed),
            rejected_calls: c.rejected_calls.load(Ordering::Relaxed),
            workers_watching: c.workers_watching.load(Ordering::Relaxed),
            trainers_pulling: c.trainers_pulling.load(Ordering::Relaxed),
        }
    }

    /// Serves on `listener` until `shutdown` resolves: TLS (or plain text on loopback), every
    /// call checked for the token, every message for its size before it is read.
    pub async fn serve(
        self,
        listener: TcpListener,
        credentials: &Credentials,
        config: &RemoteConfig,
        shutdown: impl Future<Output = ()>,
    ) -> Result<(), RemoteError> {
        let address = listener
            .local_addr()
            .map_or_else(|_| "?".into(), |a| a.to_string());
        check_insecure(credentials, &address)?;
        let failed = |reason: String| RemoteError::Serve {
            address: address.clone(),
            reason,
        };
        let mut server = Server::builder()
            .tcp_nodelay(true)
            .http2_keepalive_interval(Some(Duration::from_secs(5)))
            .http2_keepalive_timeout(Some(Duration::from_secs(10)))
            .max_concurrent_streams(Some(64))
            .concurrency_limit_per_connection(64);
        if let Transport::Tls { certificate, key } = &credentials.transport {
            let key = key
                .as_ref()
                .ok_or_else(|| failed("no private key".into()))?;
            server = server
                .tls_config(ServerTlsConfig::new().identity(Identity::from_pem(certificate, key)))
                .map_err(|e| failed(format!("TLS: {e}")))?;
        }
        let expected = format!("Bearer {}", credentials.token);
        let shared = self.shared.clone();
        let check_token = move |request: Request<()>| -> Result<Request<()>, Status> {
            let given = request
                .metadata()
                .get("authorization")
                .map(|value| value.as_bytes());
            if given.is_some_and(|given| same_secret(given, expected.as_bytes())) {
                Ok(request)
            } else {
                shared
                    .counters
                    .rejected_calls
                    .fetch_add(1, Ordering::Relaxed);
                tracing::warn!("refused a call without the right token");
                Err(Status::unauthenticated("wrong or missing token"))
            }
        };
        let service = RelayServer::new(self)
            .max_decoding_message_size(config.max_message_bytes)
            .max_encoding_message_size(config.max_message_bytes);
        server
            .add_service(tonic::service::interceptor::InterceptedService::new(
                service,
                check_token,
            ))
            .serve_with_incoming_shutdown(
                TcpIncoming::from(listener).with_nodelay(Some(true)),
                shutdown,
            )
            .await
            .map_err(|e| failed(super::connection::error_chain(&e)))
    }
}

/// Compares two secrets in time that does not depend on where they differ.
fn same_secret(given: &[u8], expected: &[u8]) -> bool {
    given.len() == expected.len()
        && given
            .iter()
            .zip(expected)
            .fold(0u8, |diff, (a, b)| diff | (a ^ b))
            == 0
}

#[tonic::async_trait]
impl relay_server::Relay for Relay {
    async fn hello(&self, request: Request<HelloRequest>) -> Result<Response<HelloReply>, Status> {
        let hello = request.into_inner();
        if hello.protocol != PROTOCOL {
            tracing::warn!(
                name = hello.name,
                version = hello.version,
                protocol = hello.protocol,
                "refused a client of another protocol"
            );
            return Err(Status::failed_precondition(format!(
                "the relay (rtrl {VERSION}) speaks protocol {PROTOCOL}, this client (rtrl {}) \
                 {}: run the same rtrl version on every machine",
                hello.version, hello.protocol
            )));
        }
        tracing::info!(name = hello.name, role = ?hello.role(), "client joined");
        Ok(Response::new(HelloReply {
            protocol: PROTOCOL,
            version: VERSION.into(),
        }))
    }

    async fn push_samples(
        &self,
        request: Request<SampleBatch>,
    ) -> Result<Response<PushReply>, Status> {
        let batch = request.into_inner();
        let steps: usize = batch.segments.iter().map(|s| s.steps.len()).sum();
        let counters = &self.shared.counters;
        counters.batches_in.fetch_add(1, Ordering::Relaxed);
        counters.steps_in.fetch_add(steps as u64, Ordering::Relaxed);
        self.shared.enqueue(batch);
        Ok(Response::new(PushReply {}))
    }

    type PullSamplesStream = ReceiverStream<Result<SampleBatch, Status>>;

    async fn pull_samples(
        &self,
        _request: Request<PullRequest>,
    ) -> Result<Response<Self::PullSamplesStream>, Status> {
        let (sender, receiver) = mpsc::channel(1);
        let shared = self.shared.clone();
        tokio::spawn(async move {
            let _pulling = Gauge::new(&shared.counters.trainers_pulling);
            loop {
                let batch = tokio::select! {
                    batch = shared.next_batch() => batch,
                    () = sender.closed() => return,
                };
                match sender.send(Ok(batch)).await {
                    Ok(()) => {
                        shared.counters.batches_out.fetch_add(1, Ordering::Relaxed);
                    }
                    Err(mpsc::error::SendError(Ok(batch))) => {
                        // The trainer went away: the batch waits for the next one.
                        shared.requeue(batch);
                        return;
                    }
                    Err(_) => return,
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(receiver)))
    }

    async fn publish_weights(
        &self,
        request: Request<Weights>,
    ) -> Result<Response<PublishReply>, Status> {
        let weights = request.into_inner();
        tracing::debug!(version = weights.version, "new weights");
        self.shared.weights.send_replace(Some(Arc::new(weights)));
        Ok(Response::new(PublishReply {}))
    }

    type WatchWeightsStream = ReceiverStream<Result<Weights, Status>>;

    async fn watch_weights(
        &self,
        request: Request<WatchRequest>,
    ) -> Result<Response<Self::WatchWeightsStream>, Status> {
        let WatchRequest { run, have_version } = request.into_inner();
        let mut newest = self.shared.weights.subscribe();
        let (sender, receiver) = mpsc::channel(1);
        let shared = self.shared.clone();
        tokio::spawn(async move {
            let _watching = Gauge::new(&shared.counters.workers_watching);
            let mut have = (run, have_version);
            loop {
                let current = newest.borrow_and_update().clone();
                if let Some(weights) = current
                    && (weights.run, weights.version) != have
                {
                    have = (weights.run, weights.version);
                    if sender.send(Ok((*weights).clone())).await.is_err() {
                        return;
                    }
                    shared.counters.weights_sent.fetch_add(1, Ordering::Relaxed);
                }
                tokio::select! {
                    changed = newest.changed() => if changed.is_err() { return },
                    () = sender.closed() => return,
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(receiver)))
    }

    async fn stats(&self, _request: Request<StatsRequest>) -> Result<Response<RelayStats>, Status> {
        Ok(Response::new(Relay::stats(self)))
    }
}

/// A relay serving in the background of this process (benchmarks, `rtrl train` tests): its
/// address, and a stop on drop.
pub struct RelayHandle {
    pub address: SocketAddr,
    pub relay: Relay,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    runtime: Option<tokio::runtime::Runtime>,
}

impl RelayHandle {
    /// Starts a relay on `listen` (port 0: any free one) on its own runtime.
    pub fn start(
        listen: &str,
        credentials: &Credentials,
        config: &RemoteConfig,
    ) -> Result<Self, RemoteError> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .map_err(|e| RemoteError::Setup(format!("starting the relay's runtime: {e}")))?;
        let listener =
            runtime
                .block_on(TcpListener::bind(listen))
                .map_err(|e| RemoteError::Serve {
                    address: listen.into(),
                    reason: e.to_string(),
                })?;
        let address = listener.local_addr().map_err(|e| RemoteError::Serve {
            address: listen.into(),
            reason: e.to_string(),
        })?;
        let relay = Relay::new(config);
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let (credentials, config, serving) = (credentials.clone(), config.clone(), relay.clone());
        runtime.spawn(async move {
            let shutdown = async {
                let _ = stopped.await;
            };
            if let Err(error) = serving
                .serve(listener, &credentials, &config, shutdown)
                .await
            {
                tracing::error!("{error}");
            }
        });
        Ok(Self {
            address,
            relay,
            stop: Some(stop),
            runtime: Some(runtime),
        })
    }
}

impl Drop for RelayHandle {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(runtime) = self.runtime.take() {
            runtime.shutdown_timeout(Duration::from_secs(1));
        }
    }
}
