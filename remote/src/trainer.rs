//! `rtrl trainer`: learns from every worker's samples. The samples are rebuilt in the replay
//! memory of a [`Learning`] (the same learner, memory, schedule and checkpoints as
//! `rtrl train`), updates follow `[train] updates_per_step` per received step, and every
//! `[remote] publish_every` updates the actor is broadcast. The relay's weights are checked
//! every 2 s, so a restarted relay gets them again at once.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tokio::sync::{mpsc, watch};

use super::connection::{self, Backoff, Client, Credentials, classify};
use super::proto::{PullRequest, Role, SampleBatch, StatsRequest, Weights};
use super::samples::SampleDecoder;
use super::{RemoteConfig, RemoteError, weights};
use learn::run_folder::POLICY_FILE;
use learn::{EpisodeReport, Learning, TrainEvent, UpdateReports};
use policy::InputShape;

/// What the trainer tells its caller besides [`TrainEvent`]s.
pub enum TrainerEvent<'a> {
    Train(TrainEvent<'a>),
    /// The actor was handed to the relay as this version.
    Published(u64),
    /// A batch that does not fit this run, discarded.
    Rejected {
        worker: &'a str,
        reason: String,
    },
    Connected,
    Disconnected(&'a str),
}

/// How the trainer reaches the relay.
#[derive(Clone, Debug)]
pub struct TrainerSettings {
    pub name: String,
    pub relay: String,
    pub credentials: Credentials,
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
}

enum Status {
    Connected,
    Disconnected(String),
    Fatal(RemoteError),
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
        }
    }

    pub fn learning(&self) -> &Learning {
        &self.learning
    }

    /// Learns until `[train] steps` samples have arrived or `stop` is raised; checkpoints on
    /// the way and at the end (the policy file is the latest actor). Fails on a refused token
    /// or a protocol mismatch; a relay that is away is waited for.
    pub fn run(
        &mut self,
        stop: &AtomicBool,
        mut on_event: impl FnMut(TrainerEvent<'_>),
    ) -> Result<(), RemoteError> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .map_err(|e| RemoteError::Setup(format!("starting the network runtime: {e}")))?;
        let (batches, mut arrivals) = mpsc::channel(16);
        let (status, mut statuses) = mpsc::unbounded_channel();
        let (newest, published) = watch::channel(None);
        runtime.spawn(pull(self.settings.clone(), batches, status.clone()));
        runtime.spawn(publish(self.settings.clone(), published, status));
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
            let Ok(Some(batch)) = wait else { continue };
            let published_before = self.learning.counters().updates / publish_every;
            self.learn(&batch, &mut reports, &mut on_event);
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
        // The last weights get a moment to reach the relay.
        std::thread::sleep(Duration::from_millis(300));
        runtime.shutdown_timeout(Duration::from_secs(1));
        Ok(())
    }

    /// One batch into the memory, its episodes reported, the updates it owes made.
    fn learn(
        &mut self,
        batch: &SampleBatch,
        reports: &mut UpdateReports,
        on_event: &mut impl FnMut(TrainerEvent<'_>),
    ) {
        let runs = match self.decoder.decode(batch) {
            Ok(runs) => runs,
            Err(error) => {
                on_event(TrainerEvent::Rejected {
                    worker: &batch.worker,
                    reason: error.to_string(),
                });
                return;
            }
        };
        let refused = runs
            .iter()
            .flat_map(|run| &run.steps)
            .find_map(|step| self.learning.check_delays(step.delays).err());
        if let Some(error) = refused {
            on_event(TrainerEvent::Rejected {
                worker: &batch.worker,
                reason: error.to_string(),
            });
            return;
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
        let counters = self.learning.counters();
        for episode in &batch.episodes {
            let report = EpisodeReport {
                episode: episode.episode,
                env_steps: counters.env_steps,
                updates: counters.updates,
                episode_return: episode.episode_return,
                length: episode.length as usize,
                finished: episode.finished,
                lap_time: episode.lap_time,
                evaluation: false,
                wall_seconds: counters.wall_seconds,
                worker: Some(batch.worker.clone()),
            };
            on_event(TrainerEvent::Train(TrainEvent::Episode(&report)));
        }
    }

    /// Hands the actor to the publishing task (which sends the newest it has); an actor that
    /// diverged is never published.
    fn publish(
        &self,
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
        newest.send_replace(Some(Arc::new(weights)));
        on_event(TrainerEvent::Published(version));
        Ok(())
    }

    fn checkpoint(&self, on_event: &mut impl FnMut(TrainerEvent<'_>)) -> Result<(), RemoteError> {
        self.learning.save()?;
        self.learning
            .write_policy(&self.learning.dir().join(POLICY_FILE))?;
        on_event(TrainerEvent::Train(TrainEvent::Checkpoint(
            self.learning.dir(),
        )));
        Ok(())
    }
}

async fn connect(settings: &TrainerSettings) -> Result<Client, RemoteError> {
    connection::connect(
        &settings.relay,
        &settings.credentials,
        &settings.config,
        Role::Trainer,
        &settings.name,
    )
    .await
}

/// Streams the relay's sample batches into `batches`, reconnecting with backoff.
async fn pull(
    settings: TrainerSettings,
    batches: mpsc::Sender<SampleBatch>,
    status: mpsc::UnboundedSender<Status>,
) {
    let mut backoff = Backoff::new(&settings.config);
    let mut down = false;
    loop {
        let stream = async {
            connect(&settings)
                .await?
                .pull_samples(PullRequest {})
                .await
                .map(tonic::Response::into_inner)
                .map_err(|status| classify(status, &settings.relay))
        };
        match stream.await {
            Ok(mut stream) => {
                backoff.succeeded();
                if down {
                    down = false;
                    let _ = status.send(Status::Connected);
                }
                loop {
                    match stream.message().await {
                        Ok(Some(batch)) => {
                            if batches.send(batch).await.is_err() {
                                return;
                            }
                        }
                        Ok(None) => break,
                        Err(error) => {
                            let error = classify(error, &settings.relay);
                            if !error.is_transient() {
                                let _ = status.send(Status::Fatal(error));
                                return;
                            }
                            break;
                        }
                    }
                }
            }
            Err(error) if error.is_transient() => {
                if !down {
                    down = true;
                    let _ = status.send(Status::Disconnected(error.to_string()));
                }
            }
            Err(error) => {
                let _ = status.send(Status::Fatal(error));
                return;
            }
        }
        tokio::time::sleep(backoff.failed()).await;
    }
}

/// Keeps the relay's weights the newest in `newest`: sends each new version, and checks every
/// 2 s that the relay still has it (a restarted relay has none).
async fn publish(
    settings: TrainerSettings,
    mut newest: watch::Receiver<Option<Arc<Weights>>>,
    status: mpsc::UnboundedSender<Status>,
) {
    let mut backoff = Backoff::new(&settings.config);
    let mut client: Option<Client> = None;
    let mut sent: Option<(u64, u64)> = None;
    loop {
        let current = newest.borrow_and_update().clone();
        let result = async {
            let client = match &mut client {
                Some(client) => client,
                None => client.insert(connect(&settings).await?),
            };
            if let Some(weights) = &current {
                let relay_has = client
                    .stats(StatsRequest {})
                    .await
                    .map_err(|s| classify(s, &settings.relay))?
                    .into_inner()
                    .weights_version;
                if sent != Some((weights.run, weights.version)) || relay_has != weights.version {
                    client
                        .publish_weights((**weights).clone())
                        .await
                        .map_err(|s| classify(s, &settings.relay))?;
                    sent = Some((weights.run, weights.version));
                }
            }
            Ok::<(), RemoteError>(())
        }
        .await;
        match result {
            Ok(()) => {
                backoff.succeeded();
                tokio::select! {
                    changed = newest.changed() => if changed.is_err() { return },
                    () = tokio::time::sleep(Duration::from_secs(2)) => {}
                }
            }
            Err(error) if error.is_transient() => {
                client = None;
                tokio::time::sleep(backoff.failed()).await;
            }
            Err(error) => {
                let _ = status.send(Status::Fatal(error));
                return;
            }
        }
    }
}
