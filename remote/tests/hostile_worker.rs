//! What a worker's credential cannot do, and a trainer that outlives its streams: a real
//! `nats-server` (started here, on loopback, with the config `rtrl serve` writes: an account
//! per worker), a real trainer learning on this thread, honest workers driving the pendulum
//! through it, and a hostile holder of a worker credential trying every route into the
//! trainer's account — reply subjects included.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use async_nats::jetstream;
use env::{Env, Pendulum};
use learn::{LearnerConfig, Learning, TrainConfig, build_learner};
use prost::Message;
use remote::credentials::{self, Key, Users};
use remote::nats::{self, SAMPLES_STREAM, WEIGHTS_STREAM, WEIGHTS_SUBJECT};
use remote::proto::Weights;
use remote::server::{ServerSetup, newest_weights_subject, server_config};
use remote::signing::{self, SigningKey};
use remote::trainer::{TrainerEvent, TrainerSettings};
use remote::worker::{self, WorkerEvent};
use remote::{
    Credentials, RemoteConfig, RemoteError, RemoteTrainer, Role, TrainerLink, Transport,
    WorkerLink, WorkerSettings,
};
use tokio_stream::StreamExt;

/// The set-up's workers: two honest ones, a hostile one, and one whose line was deleted.
const WORKERS: [&str; 4] = ["honest", "second", "mallory", "revoked"];

/// A `nats-server` of this test, killed (by PID) when dropped.
struct NatsServer {
    child: Child,
    address: String,
    config: PathBuf,
}

impl NatsServer {
    fn start(config: PathBuf, address: String) -> Self {
        let child = Command::new("nats-server")
            .arg("-c")
            .arg(&config)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("nats-server (Debian: apt-get install nats-server; ./x setup installs it)");
        let server = Self {
            child,
            address,
            config,
        };
        let deadline = Instant::now() + Duration::from_secs(20);
        while std::net::TcpStream::connect(&server.address).is_err() {
            assert!(Instant::now() < deadline, "nats-server did not listen");
            std::thread::sleep(Duration::from_millis(50));
        }
        server
    }

    /// Killed and started again on the same config and store.
    fn restart(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let config = self.config.clone();
        *self = Self::start(config, self.address.clone());
    }
}

impl Drop for NatsServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A set-up in `dir`: credentials for the trainer and [`WORKERS`] ("revoked" deleted from the
/// users file), and the server running its config.
struct SetUp {
    server: NatsServer,
    dir: PathBuf,
    config: RemoteConfig,
    trainer_key: SigningKey,
}

impl SetUp {
    fn new(dir: &Path) -> Self {
        Self::with_connections(dir, RemoteConfig::default().max_connections_per_account)
    }

    /// A set-up whose accounts take `per_account` connections each.
    fn with_connections(dir: &Path, per_account: usize) -> Self {
        let names: Vec<String> = WORKERS.iter().map(|s| s.to_string()).collect();
        let generated = credentials::generate(&[], &names).unwrap();
        let private = |name: &str, text: &str| {
            learn::run_folder::write_private(&dir.join(name), text.as_bytes()).unwrap()
        };
        private("trainer.credentials", &generated.trainer.unwrap());
        for (name, text) in &generated.workers {
            private(&format!("{name}.credentials"), text);
        }
        let users = Users {
            workers: (generated.users.workers.iter())
                .filter(|(name, _)| name != "revoked")
                .cloned()
                .collect(),
            ..generated.users
        };
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let address = format!("127.0.0.1:{port}");
        let config = RemoteConfig {
            publish_every: 20,
            batch_steps: 20,
            backoff_max: 0.5,
            max_message_bytes: 1 << 20,
            queue_bytes: 64 << 20,
            max_connections_per_account: per_account,
            ..RemoteConfig::default()
        };
        let setup = ServerSetup {
            listen: address.clone(),
            tls: None,
            users,
            store: dir.join("jetstream"),
        };
        let server_file = dir.join("nats.conf");
        std::fs::write(&server_file, server_config(&setup, &config).unwrap()).unwrap();
        let trainer = Self::read(dir, "trainer");
        let Key::Signing(trainer_key) = trainer.key else {
            panic!("the trainer's credentials hold its signing key")
        };
        Self {
            server: NatsServer::start(server_file, address),
            dir: dir.into(),
            config,
            trainer_key,
        }
    }

    fn read(dir: &Path, user: &str) -> Credentials {
        let role = if user == "trainer" {
            Role::Trainer
        } else {
            Role::Worker
        };
        let path = dir.join(format!("{user}.credentials"));
        Credentials::read(&path, role, Transport::Insecure).unwrap()
    }

    fn credentials(&self, user: &str) -> Credentials {
        Self::read(&self.dir, user)
    }

    async fn connect(&self, user: &str) -> async_nats::Client {
        nats::connect(
            &self.server.address,
            &self.credentials(user),
            &self.config,
            "probe",
        )
        .await
        .unwrap()
        .client
    }

    fn worker_link(&self, user: &str) -> WorkerLink {
        WorkerLink::Nats {
            server: self.server.address.clone(),
            credentials: Box::new(self.credentials(user)),
        }
    }
}

/// A trainer of small networks for the pendulum, writing into `dir`.
fn trainer(dir: &Path, config: &RemoteConfig) -> RemoteTrainer {
    let env = Pendulum::new(200, 0);
    let (space, action_dim) = (env.observation_space(), env.action_space().dim);
    tch::set_num_threads(1);
    tch::manual_seed(0);
    let learner_config = LearnerConfig {
        hidden: vec![16, 16],
        batch_size: 32,
        ..LearnerConfig::default()
    };
    let learner = build_learner(&space, action_dim, learner_config, tch::Device::Cpu).unwrap();
    let train = TrainConfig {
        // The tests stop it.
        steps: 100_000_000,
        start_steps: 100,
        memory_size: 20_000,
        checkpoint_every: 1_000_000,
        report_every: 100,
        ..TrainConfig::default()
    };
    let learning = Learning::new(learner, &space, action_dim, train, dir, BTreeMap::new());
    let settings = TrainerSettings {
        name: "trainer".into(),
        config: config.clone(),
        seed: 0,
    };
    RemoteTrainer::new(learning, settings)
}

/// A worker on the pendulum: the weight versions it put in use go into `versions`.
fn drive(
    link: WorkerLink,
    name: &str,
    config: &RemoteConfig,
    stop: &AtomicBool,
    versions: &Mutex<Vec<u64>>,
) -> Result<worker::WorkerReport, RemoteError> {
    let settings = WorkerSettings {
        name: name.into(),
        config: config.clone(),
        seed: 1,
        max_rate: Some(1000.0),
        episodes: None,
        verify_samples: false,
        exploration_correlation: 0.0,
    };
    let mut env = Pendulum::new(200, 1);
    worker::run(&mut env, &settings, link, stop, |event| {
        if let WorkerEvent::Weights { version, .. } = event {
            versions.lock().unwrap().push(version);
        }
    })
}

/// Waits until `done` holds, for up to `seconds`.
fn wait_until(seconds: u64, what: &str, mut done: impl FnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(seconds);
    while !done() {
        assert!(Instant::now() < deadline, "waited {seconds} s for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn newest(versions: &Mutex<Vec<u64>>) -> u64 {
    versions.lock().unwrap().last().copied().unwrap_or(0)
}

/// The streams as the trainer sees them: (made, first sequence, last sequence) of the samples'
/// stream, and the newest weights message (its headers and payload).
async fn streams(trainer: &async_nats::Client) -> ((i128, u64, u64), async_nats::Message) {
    let jetstream = jetstream::new(trainer.clone());
    let info = jetstream
        .get_stream(SAMPLES_STREAM)
        .await
        .unwrap()
        .info()
        .await
        .unwrap()
        .clone();
    let samples = (
        info.created.unix_timestamp_nanos(),
        info.state.first_sequence,
        info.state.last_sequence,
    );
    let weights = trainer
        .request(newest_weights_subject(), "".into())
        .await
        .unwrap();
    (samples, weights)
}

/// Every route a worker's credential might take into the trainer's account, tried by
/// `mallory`: publishes and requests on every subject the trainer has, every request (hello
/// included) with a reply subject the trainer or another worker reads, forged and replayed
/// weights, and subscriptions to everything.
async fn attack(setup: &SetUp, forged_key: &SigningKey) -> usize {
    let mallory = setup.connect("mallory").await;
    // Snooping: each subscription is refused by the server; nothing may arrive on any.
    let mut snoops = Vec::new();
    for subject in [
        ">",
        "_INBOX.>",
        "$JS.>",
        "rtrl.samples",
        "rtrl.samples.>",
        "rtrl.hello.>",
    ] {
        if let Ok(subscription) = mallory.subscribe(subject).await {
            snoops.push(subscription);
        }
    }
    let trainer_subjects = [
        WEIGHTS_SUBJECT,
        "rtrl.samples.honest",
        "rtrl.samples.mallory",
        "rtrl.hello.honest",
        "$JS.API.INFO",
        "$JS.API.STREAM.LIST",
        "$JS.API.STREAM.DELETE.RTRL_SAMPLES",
        "$JS.API.STREAM.PURGE.RTRL_SAMPLES",
        "$JS.API.STREAM.DELETE.RTRL_WEIGHTS",
        "$JS.API.STREAM.PURGE.RTRL_WEIGHTS",
        "$JS.API.CONSUMER.DELETE.RTRL_SAMPLES.trainer",
        "$JS.API.CONSUMER.CREATE.RTRL_SAMPLES",
        "$JS.API.DIRECT.GET.RTRL_SAMPLES",
        "$JS.ACK.RTRL_SAMPLES.trainer.1.1.1.1.1",
        "_INBOX.trainer.x",
        "_INBOX.honest.x",
    ];
    let replies = [
        WEIGHTS_SUBJECT,
        "rtrl.samples",
        "rtrl.samples.honest",
        "$JS.API.STREAM.DELETE.RTRL_SAMPLES",
        "$JS.API.STREAM.PURGE.RTRL_SAMPLES",
        "$JS.API.STREAM.DELETE.RTRL_WEIGHTS",
        "_INBOX.trainer.x",
        "_INBOX.honest.x",
        "_INBOX.second.x",
    ];
    let mut tries = 0;
    // Weights the trainer did not make, and the trainer's own from another run, as payloads.
    let newest = setup
        .connect("honest")
        .await
        .request(newest_weights_subject(), "".into())
        .await
        .unwrap();
    let mut other_run = Weights::decode(newest.payload.clone()).unwrap();
    other_run.run ^= 1;
    other_run.version += 1_000_000;
    let payloads = [
        newest.payload.to_vec(),
        other_run.encode_to_vec(),
        b"{}".to_vec(),
    ];
    for subject in trainer_subjects {
        for payload in &payloads {
            let _ = mallory.publish(subject, payload.clone().into()).await;
            tries += 1;
        }
    }
    let newest_subject = newest_weights_subject();
    let own_subjects = ["rtrl.samples", "rtrl.hello", newest_subject.as_str()];
    for subject in own_subjects.into_iter().chain(trainer_subjects) {
        for reply in replies {
            for payload in &payloads {
                let _ = mallory
                    .publish_with_reply(subject.to_string(), reply, payload.clone().into())
                    .await;
                tries += 1;
            }
        }
    }
    // Weights signed with another key, and the trainer's from another run: the honest
    // workers must skip both (published here through the trainer's own account, the route
    // no worker has: as if one existed).
    let trainer = setup.connect("trainer").await;
    let trainer_js = jetstream::new(trainer);
    let mut forged = Weights::decode(newest.payload.clone()).unwrap();
    forged.version += 2_000_000;
    nats::store_weights(&trainer_js, &forged, forged_key)
        .await
        .unwrap();
    nats::store_weights(&trainer_js, &other_run, &setup.trainer_key)
        .await
        .unwrap();
    let _ = mallory.flush().await;
    // Two seconds of traffic: nothing of anyone else's reaches a snoop.
    let heard = tokio::time::timeout(Duration::from_secs(2), async {
        let mut merged = merged(snoops);
        merged.next().await
    })
    .await;
    assert!(
        !matches!(heard, Ok(Some(_))),
        "mallory read a message not its own: {heard:?}"
    );
    tries
}

/// One stream of every subscription's messages.
fn merged(
    subscriptions: Vec<async_nats::Subscriber>,
) -> impl tokio_stream::Stream<Item = async_nats::Message> + Unpin {
    tokio_stream::StreamMap::from_iter(subscriptions.into_iter().enumerate()).map(|(_, m)| m)
}

#[test]
fn a_worker_credential_reaches_nothing_of_the_trainers_and_a_revoked_one_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let setup = SetUp::new(dir.path());
    let run = dir.path().join("run");
    let mut trainer = trainer(&run, &setup.config);
    let stop = AtomicBool::new(false);
    let published = Arc::new(Mutex::new(Vec::<u64>::new()));
    let (honest, second) = (Mutex::new(Vec::new()), Mutex::new(Vec::new()));
    let forged_key = SigningKey::from_bytes(&rand::random());
    let runtime = tokio::runtime::Runtime::new().unwrap();
    std::thread::scope(|scope| {
        let honest_worker = scope.spawn(|| {
            drive(
                setup.worker_link("honest"),
                "honest",
                &setup.config,
                &stop,
                &honest,
            )
        });
        let checks = scope.spawn(|| {
            let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                // The trainer learns and the honest worker drives with its weights.
                wait_until(120, "the honest worker's first weights", || newest(&honest) > 0);
                let trainer = runtime.block_on(setup.connect("trainer"));
                let (samples_before, _) = runtime.block_on(streams(&trainer));
                let tries = runtime.block_on(attack(&setup, &forged_key));
                eprintln!("{tries} hostile messages sent");
                // The trainer is still updating: it publishes new versions after the attack.
                let after_attack = *published.lock().unwrap().last().unwrap();
                wait_until(60, "a version published after the attack", || {
                    published.lock().unwrap().last().unwrap() > &(after_attack + 40)
                });
                // A second honest worker joins and learns from new weights.
                let second_worker = scope.spawn(|| {
                    drive(setup.worker_link("second"), "second", &setup.config, &stop, &second)
                });
                let joined = newest(&honest);
                wait_until(60, "the second worker's new weights", || newest(&second) > joined);
                // The streams are the ones there were, with what they held; the newest
                // weights are the trainer's, of its run.
                let ((made, first, last), weights) = runtime.block_on(streams(&trainer));
                assert_eq!((made, first), (samples_before.0, samples_before.1));
                assert!(last > samples_before.2, "no sample stored since the attack");
                let key = setup.trainer_key.verifying_key();
                signing::verify_weights(&key, weights.headers.as_ref(), &weights.payload)
                    .expect("the newest weights are the trainer's");
                // Neither worker drove with forged or replayed weights, and both drive on with
                // the trainer's new ones.
                let honest_now = newest(&honest);
                wait_until(60, "the honest worker's new weights", || newest(&honest) > honest_now);
                for versions in [&honest, &second] {
                    let versions = versions.lock().unwrap();
                    assert!(versions.iter().all(|&v| v < 1_000_000), "{versions:?}");
                    assert!(versions.windows(2).all(|v| v[0] < v[1]), "{versions:?}");
                }
                assert!(!second_worker.is_finished());
                // A revoked worker (its line deleted) is refused at connect.
                let revoked = runtime.block_on(nats::connect(
                    &setup.server.address,
                    &setup.credentials("revoked"),
                    &setup.config,
                    "revoked",
                ));
                let error = revoked.err().expect("the revoked worker is refused");
                assert!(
                    matches!(&error, RemoteError::Unauthenticated { user, .. } if user == "revoked"),
                    "{error}"
                );
                second_worker
            }));
            stop.store(true, Ordering::Relaxed);
            match result {
                Ok(second_worker) => second_worker.join().unwrap().unwrap(),
                Err(panic) => std::panic::resume_unwind(panic),
            }
        });
        let trained = trainer.run(
            TrainerLink::Nats {
                server: setup.server.address.clone(),
                credentials: Box::new(setup.credentials("trainer")),
            },
            &stop,
            |event| {
                if let TrainerEvent::Published(version) = event {
                    published.lock().unwrap().push(version);
                }
            },
        );
        stop.store(true, Ordering::Relaxed);
        let second_report = checks.join().unwrap();
        let honest_report = honest_worker.join().unwrap().unwrap();
        trained.unwrap();
        assert!(honest_report.batches_sent > 0 && second_report.batches_sent > 0);
    });
}

/// What the trainer's samples consumer delivers first.
async fn first_delivered(
    jetstream: &jetstream::Context,
    config: &RemoteConfig,
    feed: &mut nats::FeedPosition,
) -> u64 {
    let consumer = nats::sample_consumer(jetstream, config, feed)
        .await
        .unwrap();
    let mut messages = consumer.messages().await.unwrap();
    let message = tokio::time::timeout(Duration::from_secs(10), messages.next())
        .await
        .expect("a delivery")
        .unwrap()
        .unwrap();
    message.info().unwrap().stream_sequence
}

#[test]
fn a_stream_made_anew_is_read_from_its_first_batch() {
    let dir = tempfile::tempdir().unwrap();
    let setup = SetUp::new(dir.path());
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let trainer = jetstream::new(setup.connect("trainer").await);
        let worker = jetstream::new(setup.connect("honest").await);
        let batch = remote::proto::SampleBatch::default();
        let send = |id: String| {
            let worker = worker.clone();
            let batch = batch.clone();
            async move { nats::store_samples(&worker, &batch, &id).await.unwrap() }
        };
        let mut feed = nats::FeedPosition::default();
        nats::declare_streams(&trainer, &setup.config)
            .await
            .unwrap();
        for k in 0..5 {
            send(format!("old-{k}")).await;
        }
        // Read up to 4 (a checkpoint's position); then the stream is deleted and made again
        // (by the trainer: the first to declare it), and holds two batches.
        feed.after = 4;
        assert_eq!(first_delivered(&trainer, &setup.config, &mut feed).await, 5);
        trainer.delete_stream(SAMPLES_STREAM).await.unwrap();
        nats::declare_streams(&trainer, &setup.config)
            .await
            .unwrap();
        send("new-0".into()).await;
        send("new-1".into()).await;
        assert_eq!(first_delivered(&trainer, &setup.config, &mut feed).await, 1);
        assert_eq!(feed.after, 0);
        // A resumed trainer (no creation time known) whose position is past the new stream's
        // end reads it from its start too.
        let mut resumed = nats::FeedPosition {
            after: 4,
            stream_made: None,
        };
        assert_eq!(
            first_delivered(&trainer, &setup.config, &mut resumed).await,
            1
        );
    });
}

#[test]
fn a_trainer_learns_on_when_its_streams_are_deleted_or_purged_and_the_server_restarts() {
    let dir = tempfile::tempdir().unwrap();
    let mut setup = SetUp::new(dir.path());
    let run = dir.path().join("run");
    let mut trainer = trainer(&run, &setup.config);
    let stop = AtomicBool::new(false);
    let published = Mutex::new(Vec::<u64>::new());
    let honest = Mutex::new(Vec::new());
    let server = setup.server.address.clone();
    let trainer_credentials = setup.credentials("trainer");
    let worker_link = setup.worker_link("honest");
    let config = setup.config.clone();
    std::thread::scope(|scope| {
        let honest_worker = scope.spawn(|| drive(worker_link, "honest", &config, &stop, &honest));
        let checks = scope.spawn(|| {
            let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                let runtime = tokio::runtime::Runtime::new().unwrap();
                wait_until(120, "the honest worker's first weights", || {
                    newest(&honest) > 0
                });
                // What the trainer's consumer has read of the samples' stream as it is now
                // (0: no stream or no consumer yet).
                let read = |operator: &jetstream::Context| {
                    runtime.block_on(async {
                        let Ok(stream) = operator.get_stream(SAMPLES_STREAM).await else {
                            return 0;
                        };
                        match stream.consumer_info("trainer").await {
                            Ok(info) => info.ack_floor.stream_sequence,
                            Err(_) => 0,
                        }
                    })
                };
                // The trainer reads on (from `from` in the stream as it now is: a new stream's
                // first batches are not skipped), updates from what it reads, and the worker
                // drives with its new weights.
                let learns_on = |operator: &jetstream::Context, what: &str, from: u64| {
                    let since = Instant::now();
                    wait_until(90, &format!("the trainer reading on after {what}"), || {
                        read(operator) >= from + 5
                    });
                    let (updates, driven) =
                        (*published.lock().unwrap().last().unwrap(), newest(&honest));
                    wait_until(90, &format!("updates after {what}"), || {
                        *published.lock().unwrap().last().unwrap() > updates + 60
                    });
                    wait_until(60, &format!("new weights driven after {what}"), || {
                        newest(&honest) > driven
                    });
                    eprintln!(
                        "learning on {:.1} s after {what}",
                        since.elapsed().as_secs_f64()
                    );
                };
                let operator =
                    runtime.block_on(async { jetstream::new(setup.connect("trainer").await) });
                runtime
                    .block_on(operator.delete_stream(SAMPLES_STREAM))
                    .unwrap();
                learns_on(&operator, "the samples' stream was deleted", 0);
                let before = read(&operator);
                runtime.block_on(async {
                    let stream = operator.get_stream(SAMPLES_STREAM).await.unwrap();
                    stream.purge().await.unwrap();
                });
                learns_on(&operator, "the samples' stream was purged", before);
                let before = read(&operator);
                runtime.block_on(async {
                    let stream = operator.get_stream(SAMPLES_STREAM).await.unwrap();
                    stream.delete_consumer("trainer").await.unwrap();
                });
                learns_on(&operator, "the trainer's consumer was deleted", before);
                let before = read(&operator);
                runtime
                    .block_on(operator.delete_stream(WEIGHTS_STREAM))
                    .unwrap();
                learns_on(&operator, "the weights' stream was deleted", before);
                let before = read(&operator);
                drop(operator);
                setup.server.restart();
                let operator =
                    runtime.block_on(async { jetstream::new(setup.connect("trainer").await) });
                learns_on(&operator, "the server restarted", before);
            }));
            stop.store(true, Ordering::Relaxed);
            if let Err(panic) = result {
                std::panic::resume_unwind(panic);
            }
        });
        let trained = trainer.run(
            TrainerLink::Nats {
                server,
                credentials: Box::new(trainer_credentials),
            },
            &stop,
            |event| {
                if let TrainerEvent::Published(version) = event {
                    published.lock().unwrap().push(version);
                }
            },
        );
        stop.store(true, Ordering::Relaxed);
        checks.join().unwrap();
        honest_worker.join().unwrap().unwrap();
        trained.unwrap();
    });
}

#[test]
fn one_workers_credential_cannot_take_every_connection() {
    let dir = tempfile::tempdir().unwrap();
    let setup = SetUp::with_connections(dir.path(), 4);
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let connect = |user: &'static str| {
            let credentials = setup.credentials(user);
            let (address, config) = (setup.server.address.clone(), setup.config.clone());
            async move { nats::connect(&address, &credentials, &config, user).await }
        };
        let mut held = Vec::new();
        for _ in 0..4 {
            held.push(
                connect("mallory")
                    .await
                    .expect("within its account's limit"),
            );
        }
        let refused = connect("mallory").await;
        assert!(refused.is_err(), "a fifth connection of one account");
        // The other accounts' slots are theirs.
        let trainer = connect("trainer").await.expect("the trainer connects");
        let honest = connect("honest").await.expect("an honest worker connects");
        drop((held, trainer, honest));
    });
}
