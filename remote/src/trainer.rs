//! `rtrl trainer`: learns from every worker's samples. The samples are rebuilt in the replay
//! memory of a [`Learning`] (the same learner, memory, schedule and checkpoints as
//! `rtrl train`), updates follow `[train] updates_per_step` per received step, and every
//! `[remote] publish_every` updates the actor is broadcast. Over NATS the checkpoint keeps the
//! feed's position, and a resumed trainer reads on after it: samples it had acknowledged but
//! not yet checkpointed come again from the stream.

use std::collections::HashMap;
use std::hash::{BuildHasher, Hash, Hasher, RandomState};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use async_nats::jetstream;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tokio::sync::{Notify, mpsc, watch};
use tokio_stream::StreamExt;

use super::credentials::{Credentials, Key};
use super::link::{InProcessTrainer, TrainerLink};
use super::nats::{self, Backoff, Connection, FeedPosition, Reachability};
use super::proto::{EpisodeSummary, SampleBatch, Weights};
use super::samples::SampleDecoder;
use super::wire;
use super::{RemoteConfig, RemoteError, weights};
use learn::run_folder::POLICY_FILE;
use learn::{EpisodeReport, Evaluation, Learning, LoopFigures, Score, TrainEvent, UpdateReports};
use policy::InputShape;

/// An actor's tensors by name, as a learner's `policy_state` gives them.
type NamedTensors = Vec<(String, tch::Tensor)>;

/// What the trainer tells its caller besides [`TrainEvent`]s.
pub enum TrainerEvent<'a> {
    Train(TrainEvent<'a>),
    /// The actor was handed to the workers as this version.
    Published(u64),
    /// A batch that does not fit this run, discarded.
    Rejected {
        worker: &'a str,
        reason: String,
    },
    Connected,
    Disconnected(&'a str),
}

/// The trainer's name, `[remote]` and seed.
#[derive(Clone, Debug)]
pub struct TrainerSettings {
    pub name: String,
    pub config: RemoteConfig,
    /// Seeds the sampling of batches.
    pub seed: u64,
}

pub struct RemoteTrainer {
    learning: Learning,
    decoder: SampleDecoder,
    settings: TrainerSettings,
    /// This process's run id: workers take its versions as new even after a restart.
    run: u64,
    rng: ChaCha8Rng,
    /// A keyed digest of each actor it published, by version: an evaluated actor is kept
    /// only if it is one of them, so that a worker's token cannot make weights of its own the
    /// run's policy.
    published: HashMap<u64, u64>,
    digest_key: RandomState,
    /// Each worker's (session, sequence) of the last batch learnt from: a batch that comes
    /// again is dropped. One entry a worker user.
    last_batch: HashMap<String, (u64, u64)>,
}

enum Status {
    Connected,
    Disconnected(String),
    Fatal(RemoteError),
}

/// A sample batch as it came: its place in the feed, who sent it (the worker's user, from the
/// subject the server delivered it on; the in-process worker's own name), and the batch or why
/// it is unreadable.
struct Arrival {
    sequence: u64,
    worker: String,
    batch: Result<SampleBatch, String>,
}

impl RemoteTrainer {
    pub fn new(learning: Learning, settings: TrainerSettings) -> Self {
        let shape = learning.policy_shape();
        let decoder = SampleDecoder::new(
            InputShape {
                floats: shape.observation_dim,
                images: shape.images,
            },
            shape.action_dim,
        );
        Self {
            decoder,
            run: rand::random(),
            rng: ChaCha8Rng::seed_from_u64(settings.seed),
            settings,
            learning,
            published: HashMap::new(),
            digest_key: RandomState::new(),
            last_batch: HashMap::new(),
        }
    }

    /// The keyed digest of a weights message's run, version and tensors.
    fn digest(&self, weights: &Weights) -> u64 {
        let mut hasher = self.digest_key.build_hasher();
        (weights.run, weights.version).hash(&mut hasher);
        for tensor in &weights.tensors {
            (&tensor.name, &tensor.shape, &tensor.data).hash(&mut hasher);
        }
        hasher.finish()
    }

    pub fn learning(&self) -> &Learning {
        &self.learning
    }

    /// Learns until `[train] steps` samples have arrived or `stop` is raised; checkpoints on
    /// the way and at the end. The policy file is the best actor the workers evaluated, or the
    /// latest until one was. Fails on a refused token; a server that is away is waited for.
    pub fn run(
        &mut self,
        link: TrainerLink,
        stop: &AtomicBool,
        mut on_event: impl FnMut(TrainerEvent<'_>),
    ) -> Result<(), RemoteError> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .map_err(|e| RemoteError::Setup(format!("starting the network runtime: {e}")))?;
        let (arrived, mut arrivals) = mpsc::channel(16);
        let (status, mut statuses) = mpsc::unbounded_channel();
        let newest = match link {
            TrainerLink::Nats {
                server,
                credentials,
            } => {
                let (newest, published) = watch::channel(None);
                let feed = Feed {
                    settings: self.settings.clone(),
                    server,
                    credentials: *credentials,
                    after: self.learning.counters().feed_position,
                    run: self.run,
                };
                runtime.spawn(nats_network(feed, arrived, published, status));
                newest
            }
            TrainerLink::InProcess(InProcessTrainer { samples, weights }) => {
                runtime.spawn(in_process_feed(samples, arrived));
                weights
            }
        };
        let publish_every = self.settings.config.publish_every as u64;
        if self.learning.counters().updates > 0 {
            self.publish(&newest, &mut on_event)?;
        }
        let session = Instant::now();
        let wall_before = self.learning.counters().wall_seconds;
        let mut reports = UpdateReports::new(
            self.learning.counters(),
            self.learning.config().report_every,
        );
        let budget = self.learning.config().steps as u64;
        while self.learning.counters().env_steps < budget && !stop.load(Ordering::Relaxed) {
            while let Ok(status) = statuses.try_recv() {
                match status {
                    Status::Connected => on_event(TrainerEvent::Connected),
                    Status::Disconnected(reason) => on_event(TrainerEvent::Disconnected(&reason)),
                    // What was learnt is saved before the run stops on the error.
                    Status::Fatal(error) => {
                        self.checkpoint(&mut on_event)?;
                        return Err(error);
                    }
                }
            }
            let wait = runtime.block_on(async {
                tokio::time::timeout(Duration::from_millis(100), arrivals.recv()).await
            });
            let Ok(Some(arrival)) = wait else { continue };
            let published_before = self.learning.counters().updates / publish_every;
            self.learn(arrival, &mut reports, &mut on_event)?;
            self.learning.counters_mut().wall_seconds =
                wall_before + session.elapsed().as_secs_f64();
            let counters = self.learning.counters();
            if counters.updates / publish_every > published_before
                || (counters.updates > 0 && newest.borrow().is_none())
            {
                self.publish(&newest, &mut on_event)?;
            }
            let counters = self.learning.counters();
            if counters.env_steps >= counters.next_checkpoint {
                let every = self.learning.config().checkpoint_every as u64;
                self.learning.counters_mut().next_checkpoint += every;
                self.checkpoint(&mut on_event)?;
            }
        }
        self.checkpoint(&mut on_event)?;
        self.publish(&newest, &mut on_event)?;
        // The last weights get a moment to reach the server.
        std::thread::sleep(Duration::from_millis(300));
        runtime.shutdown_timeout(Duration::from_secs(1));
        Ok(())
    }

    /// One batch into the memory, its episodes reported (an evaluated actor kept if it is the
    /// best), the updates it owes made; the feed's position moves past it either way.
    fn learn(
        &mut self,
        arrival: Arrival,
        reports: &mut UpdateReports,
        on_event: &mut impl FnMut(TrainerEvent<'_>),
    ) -> Result<(), RemoteError> {
        self.learning.counters_mut().feed_position = arrival.sequence;
        let worker = arrival.worker.as_str();
        let batch = match arrival.batch {
            Ok(batch) => batch,
            Err(reason) => {
                on_event(TrainerEvent::Rejected { worker, reason });
                return Ok(());
            }
        };
        let batch = &batch;
        let seen = (batch.session, batch.sequence);
        if let Some(&(session, sequence)) = self.last_batch.get(worker)
            && session == seen.0
            && seen.1 <= sequence
        {
            tracing::debug!(
                worker,
                sequence = seen.1,
                "a batch that came again: dropped"
            );
            return Ok(());
        }
        self.last_batch.insert(worker.to_owned(), seen);
        let runs = match self.decoder.decode(batch) {
            Ok(runs) => runs,
            Err(error) => {
                on_event(TrainerEvent::Rejected {
                    worker,
                    reason: error.to_string(),
                });
                return Ok(());
            }
        };
        let refused = runs
            .iter()
            .flat_map(|run| &run.steps)
            .find_map(|step| self.learning.check_delays(step.delays).err());
        if let Some(error) = refused {
            on_event(TrainerEvent::Rejected {
                worker,
                reason: error.to_string(),
            });
            return Ok(());
        }
        let mut steps = 0;
        for run in &runs {
            run.push_into(self.learning.memory_mut());
            steps += run.steps.len() as u64;
        }
        self.learning
            .learn_from(steps, &mut self.rng, |update, counters| {
                if let Some(stats) = reports.add(update, counters) {
                    on_event(TrainerEvent::Train(TrainEvent::Updates(&stats)));
                }
            });
        for episode in &batch.episodes {
            if episode.finished {
                self.learning.lap_finished();
            }
            let counters = self.learning.counters();
            let report = EpisodeReport {
                episode: episode.episode,
                env_steps: counters.env_steps,
                updates: counters.updates,
                episode_return: episode.episode_return,
                length: episode.length as usize,
                finished: episode.finished,
                lap_time: episode.lap_time,
                evaluation: episode.evaluation,
                wall_seconds: counters.wall_seconds,
                worker: Some(worker.to_owned()),
                live_loop: episode.live_loop.map(LoopFigures::from),
            };
            if !episode.evaluation {
                on_event(TrainerEvent::Train(TrainEvent::Episode(&report)));
                continue;
            }
            let evaluation = Evaluation {
                report,
                positions: Vec::new(),
            };
            on_event(TrainerEvent::Train(TrainEvent::Evaluation(
                std::slice::from_ref(&evaluation),
            )));
            match self.new_best(&evaluation, episode) {
                Ok(Some((score, actor))) => {
                    self.learning
                        .write_actor(&self.learning.dir().join(POLICY_FILE), &actor)?;
                    self.learning.counters_mut().best = Some(score);
                    on_event(TrainerEvent::Train(TrainEvent::BestPolicy(&score)));
                }
                Ok(None) => {}
                Err(reason) => on_event(TrainerEvent::Rejected {
                    worker,
                    reason: format!("its evaluated actor: {reason}"),
                }),
            }
        }
        Ok(())
    }

    /// The score and actor of a worker's evaluation if it beats the best so far; an error if
    /// its weights are missing or not an actor this trainer published.
    fn new_best(
        &self,
        evaluation: &Evaluation,
        episode: &EpisodeSummary,
    ) -> Result<Option<(Score, NamedTensors)>, RemoteError> {
        let score = Score::of(
            std::slice::from_ref(evaluation),
            evaluation.report.env_steps,
        );
        if self
            .learning
            .counters()
            .best
            .is_some_and(|best| !score.beats(&best))
        {
            return Ok(None);
        }
        let sent = episode.policy.as_ref().ok_or_else(|| {
            RemoteError::Weights("an evaluation episode came without its weights".into())
        })?;
        if sent.run != self.run || self.published.get(&sent.version) != Some(&self.digest(sent)) {
            return Err(RemoteError::Weights(format!(
                "version {} is not an actor this trainer published (a trainer restarted since, \
                 or weights of the worker's own)",
                sent.version
            )));
        }
        let (_, tensors) = weights::decode(sent)?;
        let actor = weights::to_tensors(&self.learning.learner().policy_state(), &tensors)?;
        Ok(Some((score, actor)))
    }

    /// Hands the actor to the publishing task (which sends the newest it has); an actor that
    /// diverged is never published.
    fn publish(
        &mut self,
        newest: &watch::Sender<Option<Arc<Weights>>>,
        on_event: &mut impl FnMut(TrainerEvent<'_>),
    ) -> Result<(), RemoteError> {
        let counters = self.learning.counters();
        let version = counters.updates.max(1);
        let actor = self.learning.learner().policy_state();
        self.learning.check_finite(&actor)?;
        let weights = weights::encode(
            self.run,
            version,
            self.learning.policy_shape(),
            &weights::from_tensors(&actor),
            (counters.updates, counters.env_steps),
        );
        self.published.insert(version, self.digest(&weights));
        newest.send_replace(Some(Arc::new(weights)));
        on_event(TrainerEvent::Published(version));
        Ok(())
    }

    /// The checkpoint, and the latest actor as the policy file until a worker evaluated one.
    fn checkpoint(&self, on_event: &mut impl FnMut(TrainerEvent<'_>)) -> Result<(), RemoteError> {
        self.learning.save()?;
        if self.learning.counters().best.is_none() {
            self.learning
                .write_policy(&self.learning.dir().join(POLICY_FILE))?;
        }
        on_event(TrainerEvent::Train(TrainEvent::Checkpoint(
            self.learning.dir(),
        )));
        Ok(())
    }
}

/// Where the trainer's NATS feed comes from and where it starts.
struct Feed {
    settings: TrainerSettings,
    server: String,
    credentials: Credentials,
    /// The feed's position the memory holds up to (0: a new run).
    after: u64,
    /// The trainer's run, which its hello answers give.
    run: u64,
}

/// The trainer's network over NATS: connects (retrying while the server is away), answers
/// hellos, consumes the samples and publishes the weights on one connection, and reports what
/// happens to it.
async fn nats_network(
    feed: Feed,
    arrived: mpsc::Sender<Arrival>,
    published: watch::Receiver<Option<Arc<Weights>>>,
    status: mpsc::UnboundedSender<Status>,
) {
    let config = &feed.settings.config;
    let reporter = status.clone();
    let changed = move |change: Reachability| {
        let _ = reporter.send(match change {
            Reachability::Lost(reason) => Status::Disconnected(reason),
            Reachability::Back => Status::Connected,
        });
    };
    let mut changed_while_connecting = changed.clone();
    let connected = nats::connect_retrying(
        &feed.server,
        &feed.credentials,
        config,
        &feed.settings.name,
        &mut changed_while_connecting,
    )
    .await;
    let Connection { client, events } = match connected {
        Ok(connection) => connection,
        Err(error) => {
            let _ = status.send(Status::Fatal(error));
            return;
        }
    };
    let Key::Signing(key) = feed.credentials.key.clone() else {
        let reason = "the trainer's credentials hold no signing key".to_string();
        let _ = status.send(Status::Fatal(RemoteError::Setup(reason)));
        return;
    };
    let jetstream = jetstream::new(client.clone());
    let reconnected = Arc::new(Notify::new());
    tokio::spawn(nats::answer_hellos(client, feed.run, key.clone()));
    tokio::spawn(consume(
        jetstream.clone(),
        config.clone(),
        feed.after,
        arrived,
    ));
    tokio::spawn(publish(
        jetstream,
        key,
        config.clone(),
        published,
        reconnected.clone(),
        status.clone(),
    ));
    let refused = nats::follow_connection(
        events,
        &feed.server,
        &feed.credentials,
        &reconnected,
        changed,
    )
    .await;
    if let Some(error) = refused {
        let _ = status.send(Status::Fatal(error));
    }
}

/// Streams the samples into `arrived` in the stream's order, acknowledging each once it is
/// handed over; counts the batches the stream discarded before the trainer read them. A stream
/// or consumer that went away (deleted, purged, a server restarted) is declared again and read
/// on, with one warning for each gap.
async fn consume(
    jetstream: jetstream::Context,
    config: RemoteConfig,
    after: u64,
    arrived: mpsc::Sender<Arrival>,
) {
    let mut backoff = Backoff::new(&config);
    let mut feed = FeedPosition {
        after,
        stream_made: None,
    };
    let mut discarded = 0;
    let workers_subject = format!("{}.", nats::SAMPLES_SUBJECT);
    loop {
        let messages = match nats::sample_consumer(&jetstream, &config, &mut feed).await {
            // The server's idle heartbeats, every FEED_HEARTBEAT: two missed, and the feed is
            // made again (a deleted stream or consumer is noticed within seconds).
            Ok(consumer) => consumer
                .stream()
                .heartbeat(nats::FEED_HEARTBEAT)
                .expires(5 * nats::FEED_HEARTBEAT)
                .messages()
                .await
                .map_err(|e| e.to_string()),
            Err(reason) => Err(reason),
        };
        let mut messages = match messages {
            Ok(messages) => messages,
            Err(reason) => {
                tracing::debug!(reason, "no sample feed yet");
                tokio::time::sleep(backoff.failed()).await;
                continue;
            }
        };
        backoff.succeeded();
        while let Some(message) = messages.next().await {
            let message = match message {
                Ok(message) => message,
                Err(error) => {
                    tracing::debug!(%error, "the sample feed broke off: reading on");
                    break;
                }
            };
            let Ok(sequence) = message.info().map(|info| info.stream_sequence) else {
                continue;
            };
            if sequence <= feed.after {
                continue;
            }
            let gap = sequence - feed.after - 1;
            if feed.after > 0 && gap > 0 {
                discarded += gap;
                tracing::warn!(
                    batches = gap,
                    total = discarded,
                    "sample batches went before the trainer read them (the server discarded \
                     them at [remote] queue_bytes: the trainer is behind; or the stream was \
                     purged)"
                );
            }
            let worker = message
                .subject
                .strip_prefix(workers_subject.as_str())
                .unwrap_or("?")
                .to_owned();
            let batch = nats::check_protocol(message.headers.as_ref())
                .and_then(|()| wire::decode_batch(&message.payload));
            let arrival = Arrival {
                sequence,
                worker,
                batch,
            };
            if arrived.send(arrival).await.is_err() {
                return;
            }
            feed.after = sequence;
            if let Err(error) = message.ack().await {
                tracing::debug!(%error, "acknowledging a batch");
            }
        }
        tokio::time::sleep(backoff.failed()).await;
    }
}

/// Publishes each new actor on `rtrl.weights` (the stream keeps the newest for late workers),
/// and the newest again after a reconnection (the server may have lost it). Weights larger
/// than the server takes stop the run.
async fn publish(
    jetstream: jetstream::Context,
    key: ed25519_dalek::SigningKey,
    config: RemoteConfig,
    mut newest: watch::Receiver<Option<Arc<Weights>>>,
    reconnected: Arc<Notify>,
    status: mpsc::UnboundedSender<Status>,
) {
    let mut backoff = Backoff::new(&config);
    let mut sent: Option<(u64, u64)> = None;
    loop {
        let current = newest.borrow_and_update().clone();
        if let Some(weights) = current
            && sent != Some((weights.run, weights.version))
        {
            match nats::store_weights(&jetstream, &weights, &key).await {
                Ok(_) => {
                    sent = Some((weights.run, weights.version));
                    backoff.succeeded();
                }
                Err(error)
                    if error.kind() == jetstream::context::PublishErrorKind::MaxPayloadExceeded =>
                {
                    let _ = status.send(Status::Fatal(RemoteError::Setup(format!(
                        "the policy's weights do not fit in a message ({error}): raise [remote] \
                         max_message_bytes on the server and here"
                    ))));
                    return;
                }
                Err(error) => {
                    tracing::debug!(%error, "publishing the weights: trying again");
                    if error.kind() == jetstream::context::PublishErrorKind::StreamNotFound {
                        let _ = nats::declare_streams(&jetstream, &config).await;
                    }
                    tokio::time::sleep(backoff.failed()).await;
                    continue;
                }
            }
        }
        tokio::select! {
            changed = newest.changed() => if changed.is_err() { return },
            () = reconnected.notified() => sent = None,
        }
    }
}

/// An in-process link's feed: the worker's batches, numbered as they come.
async fn in_process_feed(mut samples: mpsc::Receiver<SampleBatch>, arrived: mpsc::Sender<Arrival>) {
    let mut sequence = 0;
    while let Some(batch) = samples.recv().await {
        sequence += 1;
        let arrival = Arrival {
            sequence,
            worker: batch.worker.clone(),
            batch: Ok(batch),
        };
        if arrived.send(arrival).await.is_err() {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use env::sim::{RacingSettings, SimConfig, SimEnv};
    use env::{Env, ObservationSpace};
    use learn::{LearnerConfig, TrainConfig, build_learner};

    use super::*;
    use crate::samples::{OwnedStep, SampleEncoder};

    fn space() -> (ObservationSpace, usize) {
        let env = SimEnv::new(&SimConfig::default(), &RacingSettings::default(), 0).unwrap();
        (env.observation_space(), env.action_space().dim)
    }

    /// A trainer of small sim networks writing into `dir`.
    fn trainer(dir: &std::path::Path) -> RemoteTrainer {
        let (space, action_dim) = space();
        let config = LearnerConfig {
            hidden: vec![8],
            ..LearnerConfig::default()
        };
        let learner = build_learner(&space, action_dim, config, tch::Device::Cpu).unwrap();
        let learning = Learning::new(
            learner,
            &space,
            action_dim,
            TrainConfig::default(),
            dir,
            BTreeMap::new(),
        );
        let settings = TrainerSettings {
            name: "trainer".into(),
            config: RemoteConfig::default(),
            seed: 0,
        };
        RemoteTrainer::new(learning, settings)
    }

    /// A segment of one step from and to an observation of zeros into `encoder`; the step ends
    /// its episode (terminally) when `end`.
    fn one_step(
        encoder: &mut SampleEncoder,
        space: &ObservationSpace,
        action_dim: usize,
        end: bool,
    ) {
        let observation = env::Observation {
            floats: vec![0.0; space.float_len()],
            images: None,
        };
        encoder.start(&observation).unwrap();
        let step = OwnedStep {
            action: vec![0.0; action_dim],
            reward: 1.0,
            terminal: end,
            end,
            delays: None,
            next: observation,
        };
        encoder.push(&step).unwrap();
    }

    #[test]
    fn a_workers_first_finished_lap_is_where_the_targets_anneal_counts_from() {
        let dir = tempfile::tempdir().unwrap();
        let mut trainer = trainer(dir.path());
        let (space, action_dim) = space();
        let mut reports = UpdateReports::new(trainer.learning.counters(), 1000);
        let mut encoder = SampleEncoder::new("w", None, false);
        // One-step episodes, each reported with its summary.
        let mut arrive = |trainer: &mut RemoteTrainer, sequence, finished| {
            one_step(&mut encoder, &space, action_dim, true);
            encoder.episode(EpisodeSummary {
                finished,
                ..EpisodeSummary::default()
            });
            let arrival = Arrival {
                sequence,
                worker: "w".into(),
                batch: Ok(encoder.take_batch(0, None).unwrap().unwrap()),
            };
            let mut refused = |event: TrainerEvent<'_>| {
                if let TrainerEvent::Rejected { reason, .. } = event {
                    panic!("{reason}");
                }
            };
            trainer.learn(arrival, &mut reports, &mut refused).unwrap();
        };
        arrive(&mut trainer, 1, false);
        assert_eq!(trainer.learning.counters().first_lap, None);
        arrive(&mut trainer, 2, true);
        arrive(&mut trainer, 3, true);
        assert_eq!(trainer.learning.counters().first_lap, Some(0));
    }

    #[test]
    fn a_batch_that_comes_again_is_learnt_from_once_and_a_new_worker_process_is_new() {
        let dir = tempfile::tempdir().unwrap();
        let mut trainer = trainer(dir.path());
        let (space, action_dim) = space();
        let mut reports = UpdateReports::new(trainer.learning.counters(), 1000);
        let batch = |encoder: &mut SampleEncoder| {
            one_step(encoder, &space, action_dim, false);
            encoder.take_batch(0, None).unwrap().unwrap()
        };
        let mut first_process = SampleEncoder::new("w", None, false);
        let sent = batch(&mut first_process);
        let mut steps_after = |trainer: &mut RemoteTrainer, sequence, sent: &SampleBatch| {
            let arrival = Arrival {
                sequence,
                worker: "w".into(),
                batch: Ok(sent.clone()),
            };
            trainer.learn(arrival, &mut reports, &mut |_| {}).unwrap();
            trainer.learning.counters().env_steps
        };
        assert_eq!(steps_after(&mut trainer, 1, &sent), 1);
        assert_eq!(
            steps_after(&mut trainer, 2, &sent),
            1,
            "sent again: dropped"
        );
        let next = batch(&mut first_process);
        assert_eq!(steps_after(&mut trainer, 3, &next), 2);
        // A restarted worker numbers its batches from 1 again, in a new session.
        let restarted = batch(&mut SampleEncoder::new("w", None, false));
        assert_eq!(steps_after(&mut trainer, 4, &restarted), 3);
    }

    #[test]
    fn only_an_actor_the_trainer_published_can_become_the_runs_policy() {
        let dir = tempfile::tempdir().unwrap();
        let mut trainer = trainer(dir.path());
        let (newest, _workers) = watch::channel(None);
        trainer.publish(&newest, &mut |_| {}).unwrap();
        let published = Weights::clone(newest.borrow().as_ref().unwrap());
        let evaluation = Evaluation {
            report: EpisodeReport {
                episode_return: 12.5,
                evaluation: true,
                ..EpisodeReport::default()
            },
            positions: Vec::new(),
        };
        let version = published.version;
        let sent = |weights: Option<Weights>| EpisodeSummary {
            evaluation: true,
            policy_version: version,
            policy: weights,
            ..EpisodeSummary::default()
        };

        let kept = trainer.new_best(&evaluation, &sent(Some(published.clone())));
        let (score, actor) = kept.unwrap().expect("the first evaluation is the best");
        assert_eq!(score.mean_return, 12.5);
        let ours: HashMap<String, tch::Tensor> = trainer
            .learning
            .learner()
            .policy_state()
            .into_iter()
            .collect();
        assert_eq!(actor.len(), ours.len());
        for (name, kept) in &actor {
            assert!(kept.equal(&ours[name]), "{name}");
        }

        let mut forged = published.clone();
        forged.tensors[0].data[0] ^= 1;
        let mut other_run = published.clone();
        other_run.run ^= 1;
        for (case, weights) in [("forged", Some(forged)), ("another run's", Some(other_run))] {
            let error = trainer.new_best(&evaluation, &sent(weights)).unwrap_err();
            assert!(
                error
                    .to_string()
                    .contains("not an actor this trainer published"),
                "{case}: {error}"
            );
        }
        let error = trainer.new_best(&evaluation, &sent(None)).unwrap_err();
        assert!(error.to_string().contains("without its weights"), "{error}");

        // A worse evaluation than the best is not kept.
        trainer.learning.counters_mut().best = Some(score);
        let worse = Evaluation {
            report: EpisodeReport {
                episode_return: 3.0,
                ..evaluation.report.clone()
            },
            positions: Vec::new(),
        };
        assert!(
            trainer
                .new_best(&worse, &sent(Some(published)))
                .unwrap()
                .is_none()
        );
    }
}
