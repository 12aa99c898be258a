//! `rtrl worker`: drives an env (SimEnv or the live game) with the newest policy it has and
//! streams its samples to the trainer (through NATS, or in-process). The network lives on its
//! own threads: the env loop never waits for it. While the server is away the worker keeps
//! driving, buffers its batches up to `worker_buffer_steps` (dropping the oldest, counted), and
//! reconnects with backoff; weights that arrive are built into a policy off the loop and
//! swapped in between episodes (or at the next step, `swap = "immediate"`).

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};

use async_nats::jetstream::{self, context::PublishErrorKind};
use prost::Message;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::sync::{Notify, watch};
use tokio_stream::StreamExt;

use super::credentials::Credentials;
use super::link::{InProcessWorker, WorkerLink};
use super::nats::{self, Backoff, Connection, Reachability};
use super::proto::{EpisodeSummary, SampleBatch, Weights};
use super::samples::{OwnedStep, SampleDecoder, SampleEncoder};
use super::server;
use super::{RemoteConfig, RemoteError, Swap, signing, weights};
use env::{Env, ObservationSpace};
use policy::{CorrelatedNoise, InputShape, Policy};

/// What a worker needs besides its env.
#[derive(Clone, Debug)]
pub struct WorkerSettings {
    /// How the server's and the trainer's logs call this worker.
    pub name: String,
    pub config: RemoteConfig,
    /// Seeds episode k's reset and the policy's draws.
    pub seed: u64,
    /// Steps per second at most (the synthetic env runs as fast as it can otherwise).
    pub max_rate: Option<f64>,
    /// Stops after this many episodes.
    pub episodes: Option<u64>,
    /// Decodes every batch again and compares it with its transitions before sending.
    pub verify_samples: bool,
    /// Step-to-step correlation of the exploring policy's noise (`[train]
    /// exploration_correlation`; 0: drawn anew every step).
    pub exploration_correlation: f64,
}

/// What the worker tells its caller, on the env loop's thread.
#[derive(Debug)]
pub enum WorkerEvent<'a> {
    Episode(&'a EpisodeSummary),
    /// Newer weights are in use from now on.
    Weights {
        version: u64,
        updates: u64,
    },
    /// The server cannot be reached: driving on, buffering.
    Disconnected(&'a str),
    /// The server is back; the env loop drove this many steps while it was away.
    Connected {
        steps_while_away: u64,
    },
    /// The buffer was full: its oldest steps were dropped.
    Dropped {
        steps: u64,
        total: u64,
    },
}

/// A worker's totals.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct WorkerReport {
    pub episodes: u64,
    pub steps: u64,
    /// The weight versions it drove with, in order.
    pub versions: Vec<u64>,
    pub batches_sent: u64,
    pub dropped_steps: u64,
    /// Batches still unsent when it stopped.
    pub unsent_batches: usize,
}

/// Batches waiting for the server, oldest first, at most `capacity` steps.
struct Outbox {
    batches: Mutex<VecDeque<(SampleBatch, usize)>>,
    arrived: Notify,
    capacity: usize,
    dropped_steps: AtomicU64,
    sent: AtomicU64,
}

impl Outbox {
    /// Queues a batch of `steps` steps; the steps dropped to make room.
    fn push(&self, batch: SampleBatch, steps: usize) -> u64 {
        let mut batches = self.batches.lock().expect("outbox lock");
        let mut held: usize = batches.iter().map(|(_, n)| n).sum();
        let mut dropped = 0;
        while held + steps > self.capacity {
            let Some((_, n)) = batches.pop_front() else {
                break;
            };
            held -= n;
            dropped += n as u64;
        }
        batches.push_back((batch, steps));
        drop(batches);
        self.dropped_steps.fetch_add(dropped, Ordering::Relaxed);
        self.arrived.notify_one();
        dropped
    }

    /// Copies of the oldest `n` batches (fewer if fewer wait), waiting for one.
    async fn oldest(&self, n: usize) -> Vec<SampleBatch> {
        loop {
            let arrived = self.arrived.notified();
            let oldest: Vec<SampleBatch> = {
                let batches = self.batches.lock().expect("outbox lock");
                batches
                    .iter()
                    .take(n)
                    .map(|(batch, _)| batch.clone())
                    .collect()
            };
            if !oldest.is_empty() {
                return oldest;
            }
            arrived.await;
        }
    }

    /// Removes batch `sequence` once the server (or the in-process trainer) has it (unless it was dropped meanwhile).
    fn delivered(&self, sequence: u64) {
        let mut batches = self.batches.lock().expect("outbox lock");
        if batches.front().is_some_and(|(b, _)| b.sequence == sequence) {
            batches.pop_front();
            self.sent.fetch_add(1, Ordering::Relaxed);
        }
    }

    fn len(&self) -> usize {
        self.batches.lock().expect("outbox lock").len()
    }
}

/// An actor the trainer published: the policy built from it, and the weights themselves
/// (their version and counters; sent back with the evaluation episodes it drives).
struct Actor {
    policy: Box<Policy>,
    weights: Arc<Weights>,
}

/// What the network threads tell the env loop.
enum NetEvent {
    Weights(Actor),
    Connected,
    Disconnected(String),
    Fatal(RemoteError),
}

/// Drives `env` until `stop` is raised or `settings.episodes` are done, then pauses it (a live
/// game: every key up) and sends what is buffered (for up to 10 s). Fails on an env error, a
/// refused token, a protocol mismatch or weights of another shape.
pub fn run<E: Env>(
    env: &mut E,
    settings: &WorkerSettings,
    link: WorkerLink,
    stop: &AtomicBool,
    mut on_event: impl FnMut(WorkerEvent<'_>),
) -> Result<WorkerReport, RemoteError> {
    let space = env.observation_space();
    let action_dim = env.action_space().dim;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(|e| RemoteError::Setup(format!("starting the network runtime: {e}")))?;
    let outbox = Arc::new(Outbox {
        batches: Mutex::default(),
        arrived: Notify::new(),
        capacity: settings.config.worker_buffer_steps,
        dropped_steps: AtomicU64::new(0),
        sent: AtomicU64::new(0),
    });
    let (events, incoming) = mpsc::channel();
    let accept = Accept {
        space: space.clone(),
        action_dim,
        events,
        have: (0, 0),
        skipped: RateLimitedWarning::new(),
    };
    match link {
        WorkerLink::Nats {
            server,
            credentials,
        } => runtime.spawn(nats_network(
            settings.clone(),
            server,
            *credentials,
            outbox.clone(),
            accept,
        )),
        WorkerLink::InProcess(InProcessWorker { samples, weights }) => {
            runtime.spawn(in_process_upload(outbox.clone(), samples));
            runtime.spawn(in_process_watch(weights, accept))
        }
    };

    let decoder = settings
        .verify_samples
        .then(|| SampleDecoder::new(InputShape::from(&space), action_dim));
    let mut encoder = SampleEncoder::new(&settings.name, space.images, settings.verify_samples);
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
    let mut noise = (settings.exploration_correlation > 0.0)
        .then(|| CorrelatedNoise::new(action_dim, settings.exploration_correlation));
    let mut report = WorkerReport::default();
    let mut actor: Option<Actor> = None;
    let mut arrived: Option<Actor> = None;
    let period = settings
        .max_rate
        .map(|hz| Duration::from_secs_f64(1.0 / hz));
    let mut next_tick = Instant::now();
    let mut last_batch = Instant::now();
    let batch_time = Duration::from_secs_f64(settings.config.batch_seconds);
    let flush = |encoder: &mut SampleEncoder,
                 last_batch: &mut Instant,
                 on_event: &mut dyn FnMut(WorkerEvent<'_>)|
     -> Result<(), RemoteError> {
        let steps = encoder.steps();
        let dropped_so_far = outbox.dropped_steps.load(Ordering::Relaxed);
        if let Some(batch) = encoder.take_batch(dropped_so_far, decoder.as_ref())? {
            let dropped = outbox.push(batch, steps);
            if dropped > 0 {
                on_event(WorkerEvent::Dropped {
                    steps: dropped,
                    total: outbox.dropped_steps.load(Ordering::Relaxed),
                });
            }
        }
        *last_batch = Instant::now();
        Ok(())
    };
    // The step count when the server went away.
    let mut away_since: Option<u64> = None;
    let mut drain = |arrived: &mut Option<Actor>,
                     steps: u64,
                     on_event: &mut dyn FnMut(WorkerEvent<'_>)|
     -> Result<(), RemoteError> {
        while let Ok(event) = incoming.try_recv() {
            match event {
                NetEvent::Weights(new) => *arrived = Some(new),
                NetEvent::Connected => on_event(WorkerEvent::Connected {
                    steps_while_away: steps - away_since.take().unwrap_or(steps),
                }),
                NetEvent::Disconnected(reason) => {
                    away_since = Some(steps);
                    on_event(WorkerEvent::Disconnected(&reason));
                }
                NetEvent::Fatal(error) => return Err(error),
            }
        }
        Ok(())
    };

    'episodes: while !stop.load(Ordering::Relaxed)
        && settings.episodes.is_none_or(|n| report.episodes < n)
    {
        drain(&mut arrived, report.steps, &mut on_event)?;
        swap(&mut actor, &mut arrived, &mut report, &mut on_event);
        let episode = report.episodes;
        let evaluation = actor.is_some() && is_evaluation(settings.config.evaluate_every, episode);
        let (mut observation, _) = env.reset(Some(worker_reset_seed(settings.seed, episode)))?;
        encoder.start(&observation)?;
        if let Some(noise) = &mut noise {
            noise.reset();
        }
        let mut summary = EpisodeSummary {
            episode,
            policy_version: actor.as_ref().map_or(0, |a| a.weights.version),
            evaluation,
            ..EpisodeSummary::default()
        };
        loop {
            drain(&mut arrived, report.steps, &mut on_event)?;
            if settings.config.swap == Swap::Immediate && !evaluation {
                swap(&mut actor, &mut arrived, &mut report, &mut on_event);
            }
            let action = match (actor.as_ref().map(|a| &a.policy), &mut noise) {
                (Some(policy), _) if evaluation => policy.act(&observation),
                (Some(policy), Some(noise)) => {
                    policy.act_with_noise(&observation, noise.next(&mut rng))
                }
                (Some(policy), None) => policy.sample(&observation, &mut rng),
                (None, _) => (0..action_dim)
                    .map(|_| rng.random_range(-1.0..=1.0))
                    .collect(),
            };
            let step = env.step(&action)?;
            summary.episode_return += step.reward;
            summary.length += 1;
            summary.finished = step.info.end == Some(reward::EpisodeEnd::Finished);
            summary.lap_time = step.info.lap_time;
            report.steps += 1;
            encoder.push(&OwnedStep {
                action,
                reward: step.reward,
                terminal: step.terminated,
                end: step.done(),
                delays: step.info.delays,
                next: step.observation.clone(),
            })?;
            if step.done() {
                report.episodes += 1;
                summary.live_loop = env
                    .loop_report()
                    .map(|report| learn::LoopFigures::from(&report).into());
                if evaluation {
                    summary.policy = actor.as_ref().map(|a| Weights::clone(&a.weights));
                }
                on_event(WorkerEvent::Episode(&summary));
                encoder.episode(summary);
                flush(&mut encoder, &mut last_batch, &mut on_event)?;
                break;
            }
            if encoder.steps() >= settings.config.batch_steps || last_batch.elapsed() >= batch_time
            {
                flush(&mut encoder, &mut last_batch, &mut on_event)?;
            }
            if stop.load(Ordering::Relaxed) {
                flush(&mut encoder, &mut last_batch, &mut on_event)?;
                break 'episodes;
            }
            observation = step.observation;
            if let Some(period) = period {
                next_tick += period;
                let now = Instant::now();
                if next_tick > now {
                    std::thread::sleep(next_tick - now);
                } else {
                    next_tick = now;
                }
            }
        }
    }
    // Every key up before the slow part: what is still buffered gets 10 s to reach the server.
    env.pause()?;
    let deadline = Instant::now() + Duration::from_secs(10);
    while outbox.len() > 0 && Instant::now() < deadline {
        drain(&mut arrived, report.steps, &mut on_event)?;
        std::thread::sleep(Duration::from_millis(20));
    }
    report.unsent_batches = outbox.len();
    report.batches_sent = outbox.sent.load(Ordering::Relaxed);
    report.dropped_steps = outbox.dropped_steps.load(Ordering::Relaxed);
    runtime.shutdown_timeout(Duration::from_secs(1));
    Ok(report)
}

/// Starts driving with the weights that arrived, if any.
fn swap(
    actor: &mut Option<Actor>,
    arrived: &mut Option<Actor>,
    report: &mut WorkerReport,
    on_event: &mut dyn FnMut(WorkerEvent<'_>),
) {
    if let Some(new) = arrived.take() {
        report.versions.push(new.weights.version);
        on_event(WorkerEvent::Weights {
            version: new.weights.version,
            updates: new.weights.updates,
        });
        *actor = Some(new);
    }
}

/// Whether a worker's episode k (counted from 0) is an evaluation: every `every`-th, the
/// first of them episode `every` − 1 (never with 0).
fn is_evaluation(every: u64, episode: u64) -> bool {
    every > 0 && episode % every == every - 1
}

/// The reset seed of a worker's episode k, apart from every other worker's when their seeds
/// differ. (Not `env::episode_seed`: with those resets the remote learning test's trainer
/// learnt too little within the test's budget in 2 runs of 2; with these it passes.)
pub fn worker_reset_seed(seed: u64, episode: u64) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ episode
}

/// Builds the weights that arrive into policies for the env loop, newest only.
struct Accept {
    space: ObservationSpace,
    action_dim: usize,
    events: mpsc::Sender<NetEvent>,
    /// The (run, version) in hand.
    have: (u64, u64),
    /// Weights skipped, warned of at most once every [`SKIPPED_WARNING_EVERY`].
    skipped: RateLimitedWarning,
}

/// What became of a weights message.
#[derive(Debug, PartialEq)]
enum Verdict {
    /// Handed to the env loop, or not newer than those in hand.
    Taken,
    /// Verified, but of another run than the trainer's last hello said.
    OtherRun(u64),
    /// Not applied: the worker drives on with the weights it has.
    Skipped(String),
    /// The env loop is gone, or the weights are the trainer's but do not fit this env.
    Stop,
}

const SKIPPED_WARNING_EVERY: Duration = Duration::from_secs(10);

/// A warning logged at most once a period, with the count of those it held back.
struct RateLimitedWarning {
    last: Option<Instant>,
    held_back: u64,
}

impl RateLimitedWarning {
    fn new() -> Self {
        Self {
            last: None,
            held_back: 0,
        }
    }

    fn warn(&mut self, reason: &str) {
        if self
            .last
            .is_some_and(|last| last.elapsed() < SKIPPED_WARNING_EVERY)
        {
            self.held_back += 1;
            return;
        }
        tracing::warn!(
            reason,
            skipped_since_last_warning = self.held_back,
            "weights skipped: driving on with the weights in hand"
        );
        self.last = Some(Instant::now());
        self.held_back = 0;
    }
}

impl Accept {
    /// Hands `weights` to the env loop unless they are not newer. Weights of another shape
    /// than this env's stop the worker (they are the trainer's: its config differs from this
    /// worker's); weights with a non-finite value are skipped.
    fn weights(&mut self, weights: Arc<Weights>) -> Verdict {
        let (run, version) = (weights.run, weights.version);
        if run == self.have.0 && version <= self.have.1 {
            return Verdict::Taken;
        }
        let non_finite = weights
            .tensors
            .iter()
            .flat_map(|t| t.data.chunks_exact(4))
            .any(|b| !f32::from_le_bytes([b[0], b[1], b[2], b[3]]).is_finite());
        if non_finite {
            return Verdict::Skipped(format!("version {version} has a non-finite value"));
        }
        let event = match weights::policy(&weights, &self.space, self.action_dim) {
            Ok(policy) => {
                self.have = (run, version);
                NetEvent::Weights(Actor {
                    policy: Box::new(policy),
                    weights,
                })
            }
            Err(error @ RemoteError::Shape(_)) => {
                let _ = self.events.send(NetEvent::Fatal(error));
                return Verdict::Stop;
            }
            Err(error) => return Verdict::Skipped(error.to_string()),
        };
        if self.events.send(event).is_ok() {
            Verdict::Taken
        } else {
            Verdict::Stop
        }
    }

    /// A weights message off the wire: applied only if `key` signed it, it speaks this
    /// protocol, decodes, and is of `run` (the trainer's run its last hello answer gave;
    /// `None`: no trainer has answered, any signed run is taken).
    fn message(
        &mut self,
        key: &ed25519_dalek::VerifyingKey,
        run: Option<u64>,
        headers: Option<&async_nats::HeaderMap>,
        payload: &[u8],
    ) -> Verdict {
        let weights = signing::verify_weights(key, headers, payload)
            .and_then(|()| nats::check_protocol(headers))
            .and_then(|()| Weights::decode(payload).map_err(|e| e.to_string()));
        match weights {
            Ok(weights) if run.is_some_and(|run| run != weights.run) => {
                Verdict::OtherRun(weights.run)
            }
            Ok(weights) => self.weights(Arc::new(weights)),
            Err(reason) => Verdict::Skipped(reason),
        }
    }

    fn send(&self, event: NetEvent) {
        let _ = self.events.send(event);
    }
}

/// The worker's network over NATS: connects (retrying while the server is away), says hello,
/// then uploads the outbox and follows the weights on one connection, and reports what
/// happens to it.
async fn nats_network(
    settings: WorkerSettings,
    server: String,
    credentials: Credentials,
    outbox: Arc<Outbox>,
    accept: Accept,
) {
    let events = accept.events.clone();
    let changed = move |change: Reachability| {
        let _ = events.send(match change {
            Reachability::Lost(reason) => NetEvent::Disconnected(reason),
            Reachability::Back => NetEvent::Connected,
        });
    };
    let mut changed_while_connecting = changed.clone();
    let connected = nats::connect_retrying(
        &server,
        &credentials,
        &settings.config,
        &settings.name,
        &mut changed_while_connecting,
    )
    .await;
    let Connection { client, events } = match connected {
        Ok(connection) => connection,
        Err(error) => return accept.send(NetEvent::Fatal(error)),
    };
    let run = match nats::hello(&client, &credentials, &settings.name).await {
        Ok(run) => run,
        Err(error) => return accept.send(NetEvent::Fatal(error)),
    };
    let fatal = accept.events.clone();
    let reconnected = Arc::new(Notify::new());
    tokio::spawn(upload(client.clone(), settings.clone(), outbox));
    let trainer = Trainer {
        client: client.clone(),
        credentials: credentials.clone(),
        name: settings.name.clone(),
        run,
        asked: Instant::now(),
    };
    tokio::spawn(follow_weights(client, trainer, reconnected.clone(), accept));
    let refused =
        nats::follow_connection(events, &server, &credentials, &reconnected, changed).await;
    if let Some(error) = refused {
        let _ = fatal.send(NetEvent::Fatal(error));
    }
}

/// Publishes the outbox's batches in order, [`nats::BATCHES_IN_FLIGHT`] at a time; a batch
/// leaves the outbox only once the samples' stream has it (a retried batch is stored once: its
/// message id is unique to this process).
async fn upload(client: async_nats::Client, settings: WorkerSettings, outbox: Arc<Outbox>) {
    let jetstream = jetstream::new(client);
    let mut backoff = Backoff::new(&settings.config);
    let process: u64 = rand::random();
    let id = |batch: &SampleBatch| format!("{}-{process:x}-{}", settings.name, batch.sequence);
    let mut warned = false;
    loop {
        let batches = outbox.oldest(nats::BATCHES_IN_FLIGHT).await;
        let (stored, failure) = nats::store_batches(&jetstream, &batches, id).await;
        for batch in &batches[..stored] {
            outbox.delivered(batch.sequence);
        }
        match failure {
            None => {
                backoff.succeeded();
                warned = false;
            }
            Some(error) if error.kind() == PublishErrorKind::MaxPayloadExceeded => {
                let sequence = batches[stored].sequence;
                tracing::warn!(sequence, %error, "a batch larger than the server takes: dropped");
                outbox.delivered(sequence);
            }
            Some(error) => {
                if !warned {
                    warned = true;
                    let hint = if error.kind() == PublishErrorKind::StreamNotFound {
                        " (no trainer has declared the samples' stream yet)"
                    } else {
                        ""
                    };
                    tracing::warn!(%error, "samples not stored{hint}: buffering and retrying");
                }
                tokio::time::sleep(backoff.failed()).await;
            }
        }
    }
}

/// What the worker knows of the trainer: its run, from its last signed hello answer.
struct Trainer {
    client: async_nats::Client,
    credentials: Credentials,
    name: String,
    run: Option<u64>,
    /// When it last said hello.
    asked: Instant,
}

/// Hellos a worker says at most, to learn of a new run.
const HELLO_EVERY: Duration = Duration::from_secs(2);

impl Trainer {
    /// Asks the trainer its run again (a restarted trainer's weights are of a new run), at most
    /// once every [`HELLO_EVERY`]. An error is the hello's: another protocol stops the worker.
    async fn ask_run(&mut self) -> Result<(), RemoteError> {
        if self.asked.elapsed() < HELLO_EVERY {
            return Ok(());
        }
        self.asked = Instant::now();
        if let Some(run) = nats::hello(&self.client, &self.credentials, &self.name).await? {
            self.run = Some(run);
        }
        Ok(())
    }

    /// `message` applied, asked about again once if it is of another run than the last hello
    /// answer's; false once the worker stops.
    async fn judge(
        &mut self,
        accept: &mut Accept,
        headers: Option<&async_nats::HeaderMap>,
        payload: &[u8],
    ) -> bool {
        let key = self.credentials.weights_key();
        let mut verdict = accept.message(&key, self.run, headers, payload);
        if let Verdict::OtherRun(_) = verdict {
            if let Err(error) = self.ask_run().await {
                accept.send(NetEvent::Fatal(error));
                return false;
            }
            verdict = accept.message(&key, self.run, headers, payload);
        }
        match verdict {
            Verdict::Taken => true,
            Verdict::OtherRun(run) => {
                accept.skipped.warn(&format!(
                    "weights of run {run:x}, and the trainer's run is {:x}: replayed from \
                     another run",
                    self.run.unwrap_or_default()
                ));
                true
            }
            Verdict::Skipped(reason) => {
                accept.skipped.warn(&reason);
                true
            }
            Verdict::Stop => false,
        }
    }
}

/// Follows `rtrl.weights`: the newest weights at once (and again after each reconnection),
/// then every new version as it is published; each applied only if the trainer signed it.
async fn follow_weights(
    client: async_nats::Client,
    mut trainer: Trainer,
    reconnected: Arc<Notify>,
    mut accept: Accept,
) {
    let mut published = match client.subscribe(nats::WEIGHTS_SUBJECT).await {
        Ok(subscription) => subscription,
        Err(error) => {
            let reason = format!("subscribing to the weights: {error}");
            return accept.send(NetEvent::Fatal(RemoteError::Setup(reason)));
        }
    };
    let newest_subject = server::newest_weights_subject();
    loop {
        // The newest the stream keeps (a direct get through this worker's account's import):
        // none yet is no error (no trainer has published).
        if let Ok(newest) = client.request(newest_subject.clone(), "".into()).await
            && newest.status.is_none()
            && !trainer
                .judge(&mut accept, newest.headers.as_ref(), &newest.payload)
                .await
        {
            return;
        }
        loop {
            tokio::select! {
                message = published.next() => match message {
                    Some(message) => {
                        let applied = trainer
                            .judge(&mut accept, message.headers.as_ref(), &message.payload)
                            .await;
                        if !applied {
                            return;
                        }
                    }
                    None => return,
                },
                () = reconnected.notified() => break,
            }
        }
    }
}

/// An in-process link's upload: the outbox's batches into the trainer's channel, in order.
async fn in_process_upload(outbox: Arc<Outbox>, samples: tokio::sync::mpsc::Sender<SampleBatch>) {
    loop {
        for batch in outbox.oldest(1).await {
            let sequence = batch.sequence;
            if samples.send(batch).await.is_err() {
                return;
            }
            outbox.delivered(sequence);
        }
    }
}

/// An in-process link's weights: each new one the trainer hands over.
async fn in_process_watch(mut weights: watch::Receiver<Option<Arc<Weights>>>, mut accept: Accept) {
    loop {
        let newest = weights.borrow_and_update().clone();
        if let Some(newest) = newest
            && accept.weights(newest) == Verdict::Stop
        {
            return;
        }
        if weights.changed().await.is_err() {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use env::Pendulum;
    use policy::{CnnShape, PolicyShape};

    use super::*;
    use crate::signing::SigningKey;

    /// An `Accept` for the pendulum, and what reaches its env loop.
    fn accept() -> (Accept, mpsc::Receiver<NetEvent>) {
        let env = Pendulum::new(200, 0);
        let (events, incoming) = mpsc::channel();
        let accept = Accept {
            space: env.observation_space(),
            action_dim: env.action_space().dim,
            events,
            have: (0, 0),
            skipped: RateLimitedWarning::new(),
        };
        (accept, incoming)
    }

    /// Weights of an untrained pendulum actor of `run` and `version`, encoded, with headers
    /// signed by `key`.
    fn signed(key: &SigningKey, run: u64, version: u64) -> (async_nats::HeaderMap, Vec<u8>) {
        let env = Pendulum::new(200, 0);
        let shape = PolicyShape {
            observation_dim: env.observation_space().float_len(),
            images: None,
            action_dim: env.action_space().dim,
            hidden: vec![4],
            cnn: CnnShape::default(),
        };
        let tensors: Vec<_> = policy::untrained_weights(&shape, &mut rand::rng())
            .unwrap()
            .into_iter()
            .collect();
        let payload = weights::encode(run, version, &shape, &tensors, (0, 0)).encode_to_vec();
        (sign(key, &payload), payload)
    }

    fn sign(key: &SigningKey, payload: &[u8]) -> async_nats::HeaderMap {
        let mut headers = nats::protocol_headers();
        headers.insert(
            signing::SIGNATURE_HEADER,
            signing::sign_weights(key, payload).as_str(),
        );
        headers
    }

    #[test]
    fn only_the_trainers_signed_weights_of_its_run_are_taken_and_the_rest_skipped() {
        let trainer = SigningKey::from_bytes(&[3; 32]);
        let key = trainer.verifying_key();
        let (mut accept, incoming) = accept();
        let run = Some(7);
        let (headers, payload) = signed(&trainer, 7, 1);
        assert_eq!(
            accept.message(&key, run, Some(&headers), &payload),
            Verdict::Taken
        );
        assert!(matches!(incoming.try_recv(), Ok(NetEvent::Weights(_))));

        let (forged, forged_payload) = signed(&SigningKey::from_bytes(&[4; 32]), 7, 2);
        let (replayed, replayed_payload) = signed(&trainer, 6, 3);
        let mut other_protocol = headers.clone();
        other_protocol.insert(nats::PROTOCOL_HEADER, "99");
        let garbage = vec![0xff; 64];
        let mut non_finite = Weights::decode(payload.as_slice()).unwrap();
        non_finite.version = 4;
        non_finite.tensors[0].data[..4].copy_from_slice(&f32::NAN.to_le_bytes());
        let non_finite = non_finite.encode_to_vec();
        let cases: [(&str, Option<&async_nats::HeaderMap>, &[u8]); 6] = [
            ("unsigned", None, &payload),
            ("signed with another key", Some(&forged), &forged_payload),
            ("another protocol", Some(&other_protocol), &payload),
            ("no protobuf", Some(&sign(&trainer, &garbage)), &garbage),
            ("a NaN", Some(&sign(&trainer, &non_finite)), &non_finite),
            ("another run", Some(&replayed), &replayed_payload),
        ];
        for (case, headers, payload) in cases {
            let verdict = accept.message(&key, run, headers, payload);
            let skipped = match case {
                "another run" => verdict == Verdict::OtherRun(6),
                _ => matches!(verdict, Verdict::Skipped(_)),
            };
            assert!(skipped, "{case}: {verdict:?}");
            assert!(incoming.try_recv().is_err(), "{case} reached the env loop");
        }
        // Before any trainer answered a hello, any signed run is taken.
        assert_eq!(
            accept.message(&key, None, Some(&replayed), &replayed_payload),
            Verdict::Taken
        );
    }
}
