//! Remote training on loopback with the real binaries and a real `nats-server` (started by
//! `rtrl serve` with TLS and generated credentials): a trainer and SimEnv workers learning
//! together; workers and the server killed and restarted; a trainer killed and resumed losing
//! no sample; wrong credentials refused; what a worker's credential cannot do; idle
//! connections and hostile clients that leave a real trainer and worker working.

#![cfg(feature = "torch")] // they train: the libtorch-free build has tests/play_build.rs

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use async_nats::jetstream;
use common::{Spawned, free_port, rtrl, start_server, text};
use prost::Message;
use remote::nats::{self, Connection};
use remote::proto::{Observation, SampleBatch, Segment, Step};
use remote::{Credentials, RemoteConfig, Role, Transport};
use tokio_stream::StreamExt;

/// The tests that train take turns: each runs four processes on the machine's cores.
static TRAINING: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn take_turn() -> std::sync::MutexGuard<'static, ()> {
    TRAINING
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Credentials and the config of a small run on the oval in `dir`, its `[train]` lines replaced
/// by those of `train`; the config's path.
fn setup(dir: &Path, train: &str) -> String {
    setup_with_sim(dir, train, "")
}

/// [`setup`] with `sim` added to the config's `[sim]` table. The oval: the easiest track, so
/// that a small run's returns rise within the tests' budgets.
fn setup_with_sim(dir: &Path, train: &str, sim: &str) -> String {
    let replaced = |line: &str| {
        let key = line.split('=').next().unwrap().trim();
        train
            .lines()
            .any(|own| own.split('=').next().unwrap().trim() == key)
    };
    // One update a step and τ 0.002 → 0.001 over updates 5,000–15,000: the defaults before
    // 24 December 2026, which these runs' budgets were measured with.
    let defaults = [
        "steps = 8000",
        "checkpoint_every = 2000",
        "updates_per_step = 1.0",
    ];
    let train_lines: Vec<&str> = defaults
        .into_iter()
        .filter(|line| !replaced(line))
        .chain(train.lines())
        .collect();
    let train = train_lines.join("\n");
    let creds = dir.join("creds");
    let mut gen_cert = vec!["serve", "--gen-cert", creds.to_str().unwrap()];
    for name in WORKERS {
        gen_cert.extend(["--worker", name]);
    }
    let out = rtrl(&gen_cert);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let config = dir.join("remote.toml");
    std::fs::write(
        &config,
        format!(
            "seed = 3
[sim]
track = \"oval\"
{sim}
[learner]
hidden = [64, 64]
batch_size = 64
tau_final = 0.001
tau_anneal_updates = [5000, 15000]
[train]
start_steps = 600
report_every = 100
{train}
[remote]
cert = \"{creds}/server.crt\"
key = \"{creds}/server.key\"
users = \"{creds}/users\"
store = \"{store}\"
publish_every = 150
batch_steps = 50
backoff_max = 1.0
",
            creds = creds.display(),
            store = dir.join("store").display()
        ),
    )
    .unwrap();
    config.to_str().unwrap().to_owned()
}

/// The workers the tests' set-ups admit, each with its own credentials.
const WORKERS: [&str; 6] = ["w", "w1", "w2", "survivor", "doomed", "reborn"];

/// The credentials file of `user` (a worker's name, or `trainer`) in the set-up of `config`.
fn credentials(config: &str, user: &str) -> String {
    let creds = Path::new(config).parent().unwrap().join("creds");
    creds
        .join(format!("{user}.credentials"))
        .display()
        .to_string()
}

fn start_worker(config: &str, port: u16, name: &str, seed: &str, extra: &[&str]) -> Spawned {
    let server = format!("localhost:{port}");
    let token = credentials(config, name);
    let mut args = vec![
        "--config",
        config,
        "--seed",
        seed,
        "--device",
        "cpu",
        "worker",
        "--server",
        &server,
        "--credentials",
        &token,
        "--max-rate",
        "120",
    ];
    args.extend(extra);
    Spawned::start(&args)
}

fn start_trainer(config: &str, port: u16, run: &Path, resume: bool) -> Spawned {
    let server = format!("localhost:{port}");
    let token = credentials(config, "trainer");
    let folder = if resume { "--resume" } else { "--out" };
    Spawned::start(&[
        "--config",
        config,
        "--device",
        "cpu",
        "trainer",
        "--server",
        &server,
        "--credentials",
        &token,
        folder,
        run.to_str().unwrap(),
    ])
}

/// The weight versions a worker put in use, from its `weights vN in use` lines.
fn versions(worker: &Spawned) -> Vec<u64> {
    worker
        .lines()
        .iter()
        .filter_map(|line| {
            line.strip_prefix("weights v")?
                .split_whitespace()
                .next()?
                .parse()
                .ok()
        })
        .collect()
}

fn episodes(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("episodes.jsonl"))
        .unwrap_or_default()
        .lines()
        .map(|line| serde_json::from_str(line).unwrap())
        .collect()
}

fn mean_return(episodes: &[serde_json::Value]) -> f64 {
    episodes
        .iter()
        .map(|e| e["episode_return"].as_f64().unwrap())
        .sum::<f64>()
        / episodes.len().max(1) as f64
}

#[test]
fn a_server_a_trainer_and_two_sim_workers_learn_together() {
    let _turn = take_turn();
    let dir = tempfile::tempdir().unwrap();
    // 16,000 steps: at 8,000 this run was still stuck in 6 of 11 tries (the workers' episodes
    // drive 7–8 m and stop, returning 0.7–0.9 against random driving's 0.45); at 16,000 the
    // workers' last 10 episodes returned 35–88 and the trainer's policy 62–171 in 3 of 3.
    let config = setup(dir.path(), "steps = 16000");
    let port = free_port();
    let mut server = start_server(&config, port, &[]);
    let run = dir.path().join("run");
    let mut trainer = start_trainer(&config, port, &run, false);
    let mut workers = [
        start_worker(&config, port, "w1", "11", &[]),
        start_worker(&config, port, "w2", "12", &[]),
    ];
    let status = trainer.wait(Duration::from_secs(240));
    assert!(status.success(), "{:#?}", trainer.lines());
    let summary = trainer.wait_for("samples,", Duration::from_secs(1));
    for worker in &mut workers {
        assert!(worker.terminate(Duration::from_secs(20)).success());
    }
    assert!(server.process.interrupt().success());

    let episodes = episodes(&run);
    for name in ["w1", "w2"] {
        let driven = episodes.iter().filter(|e| e["worker"] == name).count();
        assert!(
            driven >= 3,
            "{driven} episodes of {name} reached the trainer"
        );
    }
    for worker in &workers {
        let versions = versions(worker);
        assert!(versions.len() >= 3, "weight versions {versions:?}");
        assert!(versions.windows(2).all(|v| v[0] < v[1]), "{versions:?}");
        let report = worker.wait_for("\"batches_sent\"", Duration::from_secs(1));
        assert!(report.contains("\"unsent_batches\":0"), "{report}");
    }
    // Returns rise: the first episodes are random driving (0.45); the workers' last episodes
    // (the trainer's weights, sampled) or the trainer's policy drive far better. Either
    // suffices: the latest policy can be stuck (it drives into a wall after the start) where
    // the sampled episodes are not, and the other way round.
    let random = mean_return(&episodes[..10]);
    let late = mean_return(&episodes[episodes.len() - 10..]);
    let out = rtrl(&[
        "--device",
        "cpu",
        "run",
        "--policy",
        run.to_str().unwrap(),
        "--episodes",
        "2",
        "--json",
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let stdout = text(&out.stdout);
    let laps: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    let learned = laps["mean_return"].as_f64().unwrap();
    eprintln!(
        "returns: first 10 episodes {random:.2}, last 10 {late:.2}, the trainer's policy \
         {learned:.2}; {summary}"
    );
    assert!(
        late > 2.0 * random || (learned > 3.0 * random && learned > random + 2.0),
        "mean return of the first 10 episodes {random:.2}, the last 10 {late:.2}, the \
         trainer's policy {learned:.2} ({summary})"
    );
    assert!(run.join("policy.safetensors").exists());
    assert!(run.join("checkpoint/memory.safetensors").exists());
}

#[test]
fn workers_and_the_server_killed_and_restarted_are_rejoined() {
    let _turn = take_turn();
    let dir = tempfile::tempdir().unwrap();
    let config = setup(dir.path(), "");
    let port = free_port();
    let mut server = start_server(&config, port, &[]);
    let run = dir.path().join("run");
    let mut trainer = start_trainer(&config, port, &run, false);
    let mut survivor = start_worker(&config, port, "survivor", "21", &[]);
    let mut doomed = start_worker(&config, port, "doomed", "22", &[]);
    // Wait for learning to start, then kill a worker mid-stream and start it again.
    survivor.wait_for(" in use (", Duration::from_secs(120));
    doomed.kill();
    let mut reborn = start_worker(&config, port, "reborn", "23", &[]);
    reborn.wait_for(" in use (", Duration::from_secs(30));

    // The server vanishes; the workers drive on and buffer; the server started again on the
    // same port and store is rejoined by everyone, and new weights come.
    let before = *versions(&survivor).last().unwrap();
    server.kill();
    survivor.wait_for("server away", Duration::from_secs(20));
    std::thread::sleep(Duration::from_secs(2));
    let mut server = start_server(&config, port, &[]);
    let back = survivor.wait_for("connected to the server again", Duration::from_secs(30));
    let away: u64 = back
        .split(['(', ' '])
        .find_map(|word| word.parse().ok())
        .unwrap_or_else(|| panic!("no step count in {back:?}"));
    assert!(
        away > 50,
        "the worker drove on while the server was away: {back}"
    );
    let deadline = Instant::now() + Duration::from_secs(120);
    while versions(&survivor).last().is_none_or(|&v| v <= before) {
        assert!(
            Instant::now() < deadline,
            "no new weights after the server came back"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let status = trainer.wait(Duration::from_secs(240));
    assert!(status.success(), "{:#?}", trainer.lines());
    for worker in [&mut survivor, &mut reborn] {
        assert!(worker.terminate(Duration::from_secs(20)).success());
    }
    assert!(server.process.interrupt().success());
    let episodes = episodes(&run);
    for name in ["survivor", "reborn"] {
        assert!(
            episodes.iter().any(|e| e["worker"] == name),
            "no episode of {name}"
        );
    }
}

/// The `env_steps` of the checkpoint in `run`.
fn checkpoint_steps(run: &Path) -> u64 {
    let file =
        learn::TensorFile::read(&run.join("checkpoint/learner.safetensors")).expect("a checkpoint");
    let counters: serde_json::Value =
        serde_json::from_str(file.metadata("rtrl.counters").unwrap()).unwrap();
    counters["env_steps"].as_u64().unwrap()
}

#[test]
fn a_trainer_killed_and_resumed_loses_no_sample_it_had_acknowledged() {
    let _turn = take_turn();
    let dir = tempfile::tempdir().unwrap();
    // A budget no run reaches: the trainer is stopped by hand. Episodes of at most 200 steps,
    // so that the worker's 40 take minutes even once the policy laps.
    let config = setup_with_sim(
        dir.path(),
        "steps = 1000000\ncheckpoint_every = 1000",
        "ep_max_length = 200",
    );
    let port = free_port();
    let mut server = start_server(&config, port, &[]);
    let run = dir.path().join("run");
    let mut trainer = start_trainer(&config, port, &run, false);
    let mut worker = start_worker(&config, port, "w", "41", &["--episodes", "40"]);
    // Killed well after its first checkpoint (1,000 steps), with batches acknowledged since.
    let deadline = Instant::now() + Duration::from_secs(120);
    while episodes(&run)
        .last()
        .is_none_or(|e| e["env_steps"].as_u64().unwrap() < 1600)
    {
        assert!(Instant::now() < deadline, "{:#?}", trainer.lines());
        std::thread::sleep(Duration::from_millis(50));
    }
    trainer.kill();
    let checkpointed = checkpoint_steps(&run);
    let learnt = episodes(&run).last().unwrap()["env_steps"]
        .as_u64()
        .unwrap();
    assert!(checkpointed < learnt, "{checkpointed} ≥ {learnt}");
    let mut resumed = start_trainer(&config, port, &run, true);
    assert!(worker.wait(Duration::from_secs(120)).success());
    let report = worker.wait_for("\"batches_sent\"", Duration::from_secs(1));
    let report: serde_json::Value =
        serde_json::from_str(report.split_once(": ").unwrap().1).unwrap();
    assert_eq!(report["unsent_batches"], 0, "{report}");
    let driven = report["steps"].as_u64().unwrap();
    // The worker's last episode reaches the resumed trainer with every step before it (an
    // update a step: minutes on a loaded machine).
    let deadline = Instant::now() + Duration::from_secs(300);
    let last = loop {
        let last = episodes(&run)
            .into_iter()
            .rfind(|e| e["episode"].as_u64() == Some(39));
        if let Some(last) = last {
            break last;
        }
        assert!(Instant::now() < deadline, "{:#?}", resumed.lines());
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(
        last["env_steps"].as_u64().unwrap(),
        driven,
        "the worker drove {driven} steps; checkpoint at {checkpointed}, {learnt} learnt when \
         killed: {:#?}",
        resumed.lines()
    );
    assert!(resumed.terminate(Duration::from_secs(30)).success());
    assert_eq!(checkpoint_steps(&run), driven);
    assert!(server.process.interrupt().success());
}

#[test]
fn a_trainer_stopped_by_a_server_that_refuses_it_saves_what_it_learnt() {
    let _turn = take_turn();
    let dir = tempfile::tempdir().unwrap();
    // Checkpoints only at the end: whatever the trainer learns, its one chance to keep it is
    // the save when it stops.
    let config = setup(dir.path(), "checkpoint_every = 100000");
    let port = free_port();
    let mut server = start_server(&config, port, &[]);
    let run = dir.path().join("run");
    let mut trainer = start_trainer(&config, port, &run, false);
    let mut worker = start_worker(&config, port, "w", "31", &[]);
    worker.wait_for(" in use (", Duration::from_secs(120));
    // The server comes back with another trainer's token: the trainer's reconnection is
    // refused, which no backoff cures.
    server.kill();
    let users = std::fs::read_to_string(dir.path().join("creds/users")).unwrap();
    let other_users: String = users
        .lines()
        .map(|line| match line.strip_prefix("trainer ") {
            Some(_) => "trainer 0123456789abcdef0123456789abcdef\n".to_string(),
            None => format!("{line}\n"),
        })
        .collect();
    let other = dir.path().join("other-users");
    learn::run_folder::write_private(&other, other_users.as_bytes()).unwrap();
    let other = other.to_str().unwrap();
    let _server = start_server(&config, port, &["--users", other]);
    let status = trainer.wait(Duration::from_secs(60));
    assert!(!status.success(), "{:#?}", trainer.lines());
    let learnt: u64 = episodes(&run)
        .iter()
        .map(|e| e["env_steps"].as_u64().unwrap())
        .max()
        .expect("episodes learnt from");
    assert!(
        checkpoint_steps(&run) >= learnt,
        "checkpoint at {} steps, {learnt} learnt: {:#?}",
        checkpoint_steps(&run),
        trainer.lines()
    );
    worker.kill();
}

#[test]
fn a_worker_with_the_trainers_credentials_or_a_wrong_token_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let config = setup(dir.path(), "");
    let port = free_port();
    let mut server = start_server(&config, port, &[]);
    let address = format!("localhost:{port}");
    let run_worker = |credentials: &str| {
        let out = rtrl(&[
            "--config",
            &config,
            "worker",
            "--server",
            &address,
            "--credentials",
            credentials,
            "--episodes",
            "1",
        ]);
        assert!(!out.status.success());
        text(&out.stderr)
    };
    let stderr = run_worker(&credentials(&config, "trainer"));
    assert!(
        stderr.contains("these are the trainer's credentials"),
        "{stderr}"
    );
    // The worker's own file with another token: the server refuses it.
    let own = std::fs::read_to_string(credentials(&config, "w")).unwrap();
    let token = own
        .lines()
        .find_map(|line| line.strip_prefix("token = "))
        .unwrap();
    let wrong = dir.path().join("wrong.credentials");
    learn::run_folder::write_private(
        &wrong,
        own.replace(token, "\"0123456789abcdef0123456789abcdef\"")
            .as_bytes(),
    )
    .unwrap();
    let stderr = run_worker(wrong.to_str().unwrap());
    assert!(stderr.contains("refused worker \"w\""), "{stderr}");
    assert!(server.process.interrupt().success());
}

/// A client of the server in `config` as `user` (`trainer` or a worker's name).
async fn connect(config: &str, port: u16, user: &str) -> Connection {
    let creds = Path::new(config).parent().unwrap().join("creds");
    let role = if user == "trainer" {
        Role::Trainer
    } else {
        Role::Worker
    };
    let transport = Transport::Tls {
        certificate: creds.join("server.crt"),
    };
    let credentials =
        Credentials::read(Path::new(&credentials(config, user)), role, transport).unwrap();
    let address = format!("localhost:{port}");
    nats::connect(&address, &credentials, &RemoteConfig::default(), "probe")
        .await
        .unwrap()
}

fn batch(worker: &str, protocol_valid: bool) -> (SampleBatch, async_nats::HeaderMap) {
    let batch = SampleBatch {
        worker: worker.into(),
        segments: vec![Segment {
            first: Some(Observation {
                floats: vec![0.5; 83],
                frames: vec![],
            }),
            steps: vec![Step::default()],
        }],
        ..SampleBatch::default()
    };
    let mut headers = nats::protocol_headers();
    if !protocol_valid {
        headers.insert(nats::PROTOCOL_HEADER, "99");
    }
    (batch, headers)
}

#[test]
fn a_worker_credential_cannot_publish_weights_consume_samples_or_read_the_trainer_inbox() {
    let dir = tempfile::tempdir().unwrap();
    let config = setup(dir.path(), "");
    let port = free_port();
    let mut server = start_server(&config, port, &[]);
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let trainer = connect(&config, port, "trainer").await.client;
        let trainer_js = jetstream::new(trainer.clone());
        nats::declare_streams(&trainer_js, &RemoteConfig::default())
            .await
            .unwrap();
        let worker = connect(&config, port, "w").await.client;
        let worker_js = jetstream::new(worker.clone());
        // What a worker may do: store samples.
        let (sample, _) = batch("w", true);
        nats::store_samples(&worker_js, &sample, "probe-1")
            .await
            .unwrap();
        // Snooping subscriptions: the samples' subject and the trainer's inbox.
        let mut samples = worker.subscribe(nats::SAMPLES_SUBJECT).await.unwrap();
        let mut inbox = worker.subscribe("_INBOX.trainer.>").await.unwrap();
        let mut other_inbox = worker.subscribe("_INBOX.w1.>").await.unwrap();
        // Weights from a worker: refused, so never stored.
        let forged = remote::weights::encode(
            7,
            1,
            &policy::PolicyShape {
                observation_dim: 1,
                images: None,
                action_dim: 1,
                hidden: vec![1],
                cnn: Default::default(),
            },
            &[],
            (0, 0),
        );
        let own_key = remote::signing::SigningKey::from_bytes(&[1; 32]);
        let refused = tokio::time::timeout(
            Duration::from_secs(15),
            nats::store_weights(&worker_js, &forged, &own_key),
        )
        .await;
        assert!(
            !matches!(refused, Ok(Ok(()))),
            "a worker stored weights: {refused:?}"
        );
        let weights = trainer_js
            .get_stream(nats::WEIGHTS_STREAM)
            .await
            .unwrap()
            .info()
            .await
            .unwrap()
            .state
            .messages;
        assert_eq!(weights, 0, "the weights stream holds a worker's message");
        // A consumer of the samples: refused.
        let consumer = tokio::time::timeout(
            Duration::from_secs(15),
            nats::sample_consumer(
                &worker_js,
                &RemoteConfig::default(),
                &mut Default::default(),
            ),
        )
        .await;
        assert!(
            !matches!(consumer, Ok(Ok(_))),
            "a worker made a consumer of the samples"
        );
        // The trainer reads the sample (its inbox busy), the worker's snoops get nothing.
        let trainer_consumer = nats::sample_consumer(
            &trainer_js,
            &RemoteConfig::default(),
            &mut Default::default(),
        )
        .await
        .unwrap();
        let mut feed = trainer_consumer.messages().await.unwrap();
        let read = feed.next().await.unwrap().unwrap();
        assert_eq!(SampleBatch::decode(read.payload.clone()).unwrap(), sample);
        let (another, _) = batch("w", true);
        nats::store_samples(&worker_js, &another, "probe-2")
            .await
            .unwrap();
        let snooped = tokio::time::timeout(Duration::from_secs(2), async {
            tokio::select! {
                message = samples.next() => message,
                message = inbox.next() => message,
                message = other_inbox.next() => message,
            }
        })
        .await;
        assert!(
            !matches!(snooped, Ok(Some(_))),
            "a worker read another's message: {snooped:?}"
        );
    });
    assert!(server.process.interrupt().success());
}

#[test]
fn idle_connections_and_hostile_clients_leave_a_trainer_and_a_worker_working() {
    let _turn = take_turn();
    let dir = tempfile::tempdir().unwrap();
    let config = setup(dir.path(), "steps = 2500");
    let port = free_port();
    let mut server = start_server(&config, port, &[]);
    // A worker's credential sending what is no sample batch, and batches of another protocol.
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let hostile = runtime.block_on(async {
        let worker = connect(&config, port, "w").await.client;
        worker
            .publish_with_headers(
                nats::SAMPLES_SUBJECT,
                nats::protocol_headers(),
                vec![0xff; 4096].into(),
            )
            .await
            .unwrap();
        let (sample, other_protocol) = batch("hostile", false);
        worker
            .publish_with_headers(
                nats::SAMPLES_SUBJECT,
                other_protocol,
                sample.encode_to_vec().into(),
            )
            .await
            .unwrap();
        worker.flush().await.unwrap();
        worker
    });
    // 2,000 connections that never say anything (the server closes each after its
    // authentication timeout), opened in a thread that holds them through the run.
    let (opened, holding) = std::sync::mpsc::channel();
    let idle = std::thread::spawn(move || {
        let mut held = Vec::new();
        for _ in 0..2000 {
            // Out of file descriptors (a low limit) ends the flood, not the test.
            match std::net::TcpStream::connect(("127.0.0.1", port)) {
                Ok(stream) => held.push(stream),
                Err(_) => break,
            }
        }
        opened.send(held.len()).unwrap();
        std::thread::sleep(Duration::from_secs(20));
    });
    let held = holding.recv().unwrap();
    let run = dir.path().join("run");
    let mut trainer = start_trainer(&config, port, &run, false);
    let mut worker = start_worker(&config, port, "w", "51", &[]);
    let status = trainer.wait_fed_by(&mut worker, Duration::from_secs(180));
    assert!(status.success(), "{:#?}", trainer.lines());
    assert!(worker.terminate(Duration::from_secs(20)).success());
    assert!(versions(&worker).len() >= 2, "{:#?}", worker.lines());
    assert!(episodes(&run).iter().all(|e| e["worker"] == "w"));
    eprintln!("{held} idle connections were opened");
    drop(hostile);
    idle.join().unwrap();
    assert!(server.process.interrupt().success());
}
