//! Remote training on loopback with the real binaries: a relay (TLS, a generated certificate
//! and token), a trainer and SimEnv workers learning together; workers and the relay killed and
//! restarted; a wrong token refused; oversized and garbage messages refused without the relay
//! failing or growing.

#![cfg(feature = "torch")] // they train: the libtorch-free build has tests/play_build.rs

mod common;

use std::io::Write;
use std::net::TcpStream;
use std::path::Path;
use std::time::{Duration, Instant};

use common::{Spawned, rtrl, text};
use remote::RemoteConfig;
use remote::connection::{self, Credentials, Transport};
use remote::proto::{
    HelloRequest, Observation, PushReply, Role, SampleBatch, Segment, StatsRequest, Step,
};

/// The tests that train take turns: each runs four processes on the machine's cores.
static TRAINING: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn take_turn() -> std::sync::MutexGuard<'static, ()> {
    TRAINING
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Writes credentials and the config of a small run into `dir`; the config's path.
fn setup(dir: &Path, extra: &str) -> String {
    let creds = dir.join("creds");
    let out = rtrl(&["serve", "--gen-cert", creds.to_str().unwrap()]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let config = dir.join("remote.toml");
    std::fs::write(
        &config,
        format!(
            "seed = 3
[learner]
hidden = [64, 64]
batch_size = 64
[train]
steps = 8000
start_steps = 600
checkpoint_every = 2000
report_every = 100
[remote]
listen = \"127.0.0.1:0\"
token_file = \"{creds}/token\"
cert = \"{creds}/relay.crt\"
key = \"{creds}/relay.key\"
publish_every = 150
batch_steps = 50
backoff_max = 1.0
{extra}",
            creds = creds.display()
        ),
    )
    .unwrap();
    config.to_str().unwrap().to_owned()
}

/// Starts `rtrl serve` and returns it with the port it listens on.
fn start_relay(config: &str, listen: Option<&str>) -> (Spawned, u16) {
    let mut args = vec!["--config", config, "serve"];
    if let Some(listen) = listen {
        args.extend(["--listen", listen]);
    }
    let relay = Spawned::start(&args);
    let line = relay.wait_for("relay on", Duration::from_secs(20));
    let port = line
        .split_whitespace()
        .find_map(|word| word.rsplit_once(':').and_then(|(_, p)| p.parse().ok()))
        .unwrap_or_else(|| panic!("no port in {line:?}"));
    (relay, port)
}

fn start_worker(config: &str, port: u16, name: &str, seed: &str) -> Spawned {
    let relay = format!("localhost:{port}");
    Spawned::start(&[
        "--config",
        config,
        "--seed",
        seed,
        "--device",
        "cpu",
        "worker",
        "--relay",
        &relay,
        "--name",
        name,
        "--max-rate",
        "120",
    ])
}

fn start_trainer(config: &str, port: u16, out: &Path) -> Spawned {
    let relay = format!("localhost:{port}");
    Spawned::start(&[
        "--config",
        config,
        "--device",
        "cpu",
        "trainer",
        "--relay",
        &relay,
        "--out",
        out.to_str().unwrap(),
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
        .unwrap()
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
fn a_relay_a_trainer_and_two_sim_workers_learn_together() {
    let _turn = take_turn();
    let dir = tempfile::tempdir().unwrap();
    let config = setup(dir.path(), "");
    let (mut relay, port) = start_relay(&config, None);
    let run = dir.path().join("run");
    let mut trainer = start_trainer(&config, port, &run);
    let mut workers = [
        start_worker(&config, port, "w1", "11"),
        start_worker(&config, port, "w2", "12"),
    ];
    let status = trainer.wait(Duration::from_secs(240));
    assert!(status.success(), "{:#?}", trainer.lines());
    let summary = trainer.wait_for("samples,", Duration::from_secs(1));
    for worker in &mut workers {
        assert!(worker.terminate(Duration::from_secs(20)).success());
    }
    assert!(relay.terminate(Duration::from_secs(10)).success());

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
    // Returns rise: the first episodes are random driving; the workers' last episodes (the
    // trainer's weights, sampled) or the trainer's policy drive far better. Either, because at
    // 8,000 steps the deterministic policy is bimodal across runs of this very test — it laps
    // (266.7) or stands at the start (0.65) while the workers' last episodes return 2–5 — the
    // collapse to stopping that docs/experiments/stability.md measures.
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
fn workers_and_the_relay_killed_and_restarted_are_rejoined() {
    let _turn = take_turn();
    let dir = tempfile::tempdir().unwrap();
    let config = setup(dir.path(), "");
    let (mut relay, port) = start_relay(&config, None);
    let run = dir.path().join("run");
    let mut trainer = start_trainer(&config, port, &run);
    let mut survivor = start_worker(&config, port, "survivor", "21");
    let mut doomed = start_worker(&config, port, "doomed", "22");
    // Wait for learning to start, then kill a worker mid-stream and start it again.
    survivor.wait_for(" in use (", Duration::from_secs(120));
    doomed.kill();
    let mut reborn = start_worker(&config, port, "reborn", "23");
    reborn.wait_for(" in use (", Duration::from_secs(30));

    // The relay vanishes; the workers drive on and buffer; a new relay on the same port is
    // rejoined by everyone and gets the weights again.
    let before = *versions(&survivor).last().unwrap();
    relay.kill();
    survivor.wait_for("relay away", Duration::from_secs(20));
    std::thread::sleep(Duration::from_secs(2));
    let listen = format!("127.0.0.1:{port}");
    let (mut relay, _) = start_relay(&config, Some(&listen));
    let back = survivor.wait_for("connected to the relay again", Duration::from_secs(20));
    let away: u64 = back
        .split(['(', ' '])
        .find_map(|word| word.parse().ok())
        .unwrap_or_else(|| panic!("no step count in {back:?}"));
    assert!(
        away > 50,
        "the worker drove on while the relay was away: {back}"
    );
    let deadline = Instant::now() + Duration::from_secs(120);
    while versions(&survivor).last().is_none_or(|&v| v <= before) {
        assert!(
            Instant::now() < deadline,
            "no new weights after the relay came back"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let status = trainer.wait(Duration::from_secs(240));
    assert!(status.success(), "{:#?}", trainer.lines());
    for worker in [&mut survivor, &mut reborn] {
        assert!(worker.terminate(Duration::from_secs(20)).success());
    }
    assert!(relay.terminate(Duration::from_secs(10)).success());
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
fn a_trainer_stopped_by_a_relay_that_refuses_it_saves_what_it_learnt() {
    let _turn = take_turn();
    let dir = tempfile::tempdir().unwrap();
    // Checkpoints only at the end: whatever the trainer learns, its one chance to keep it is
    // the save when it stops.
    let config = setup(dir.path(), "");
    let text = std::fs::read_to_string(&config).unwrap();
    std::fs::write(
        &config,
        text.replace("checkpoint_every = 2000", "checkpoint_every = 100000"),
    )
    .unwrap();
    let (mut relay, port) = start_relay(&config, None);
    let run = dir.path().join("run");
    let mut trainer = start_trainer(&config, port, &run);
    let mut worker = start_worker(&config, port, "w", "31");
    worker.wait_for(" in use (", Duration::from_secs(120));
    // The relay comes back with another token: the trainer's reconnection is refused, which no
    // backoff cures.
    relay.kill();
    let wrong = dir.path().join("other-token");
    std::fs::write(&wrong, "0123456789abcdef0123456789abcdef\n").unwrap();
    let listen = format!("127.0.0.1:{port}");
    let other = Spawned::start(&[
        "--config",
        &config,
        "serve",
        "--listen",
        &listen,
        "--token-file",
        wrong.to_str().unwrap(),
    ]);
    other.wait_for("relay on", Duration::from_secs(20));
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
    // The worker is refused by the new relay too (it stops on that, or is stopped here).
    worker.kill();
}

#[test]
fn a_client_with_a_wrong_token_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let config = setup(dir.path(), "");
    let (mut relay, port) = start_relay(&config, None);
    let wrong = dir.path().join("wrong-token");
    std::fs::write(&wrong, "0123456789abcdef0123456789abcdef\n").unwrap();
    let relay_address = format!("localhost:{port}");
    let out = rtrl(&[
        "--config",
        &config,
        "worker",
        "--relay",
        &relay_address,
        "--token-file",
        wrong.to_str().unwrap(),
        "--episodes",
        "1",
    ]);
    assert!(!out.status.success());
    let stderr = text(&out.stderr);
    assert!(stderr.contains("refused this client's token"), "{stderr}");
    assert!(relay.terminate(Duration::from_secs(10)).success());
    let last = relay.lines().join("\n");
    assert!(!last.contains(" 0 calls refused"), "{last}");
}

/// Bytes where a SampleBatch has its segments: not a Segment.
#[derive(Clone, PartialEq, prost::Message)]
struct Garbage {
    #[prost(bytes = "vec", tag = "3")]
    segments: Vec<u8>,
}

/// The relay's resident memory, kB.
fn resident_kb(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    status
        .lines()
        .find_map(|line| line.strip_prefix("VmRSS:"))
        .and_then(|value| value.split_whitespace().next()?.parse().ok())
        .unwrap()
}

#[test]
fn oversized_and_garbage_messages_are_refused_and_the_relay_stays_small() {
    let dir = tempfile::tempdir().unwrap();
    let config = setup(
        dir.path(),
        "max_message_bytes = 65536\nrelay_queue_bytes = 1048576\n",
    );
    let (mut relay, port) = start_relay(&config, None);
    let pid = relay.process.0.id();
    let creds = dir.path().join("creds");
    let remote = RemoteConfig {
        token_file: Some(creds.join("token")),
        cert: Some(creds.join("relay.crt")),
        // This client would send anything.
        max_message_bytes: 64 << 20,
        ..RemoteConfig::default()
    };
    let credentials = Credentials::load(&remote, false, false).unwrap();
    assert!(matches!(credentials.transport, Transport::Tls { .. }));
    let address = format!("localhost:{port}");
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let huge = SampleBatch {
        worker: "x".into(),
        segments: vec![Segment {
            first: Some(Observation {
                floats: vec![0.5; 1 << 20],
                frames: vec![],
            }),
            steps: vec![Step::default()],
        }],
        ..SampleBatch::default()
    };
    let rounds = |n: usize| {
        for _ in 0..n {
            // Bytes that are not TLS, then a TLS connection that sends a 4 MB message.
            let mut raw = TcpStream::connect(("127.0.0.1", port)).unwrap();
            let junk: Vec<u8> = (0..1 << 20)
                .map(|i: u32| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
                .collect();
            let _ = raw.write_all(&junk);
            drop(raw);
            let refused = runtime.block_on(async {
                let mut client =
                    connection::connect(&address, &credentials, &remote, Role::Observer, "probe")
                        .await
                        .unwrap();
                client.push_samples(huge.clone()).await.unwrap_err()
            });
            assert_eq!(refused.code(), tonic::Code::OutOfRange, "{refused:?}");
        }
    };
    rounds(3);
    let settled = resident_kb(pid);
    rounds(20);
    let after = resident_kb(pid);
    assert!(
        after < settled + 20_000,
        "the relay grew from {settled} kB to {after} kB"
    );
    // A valid frame whose bytes are not a SampleBatch, and a client of another protocol.
    let (garbage, version) = runtime.block_on(async {
        let mut client =
            connection::connect(&address, &credentials, &remote, Role::Observer, "probe")
                .await
                .unwrap();
        let version = client
            .hello(HelloRequest {
                protocol: 99,
                ..HelloRequest::default()
            })
            .await
            .unwrap_err();
        let endpoint = tonic::transport::Endpoint::from_shared(format!("https://{address}"))
            .unwrap()
            .tls_config(
                tonic::transport::ClientTlsConfig::new()
                    .ca_certificate(tonic::transport::Certificate::from_pem(
                        std::fs::read(creds.join("relay.crt")).unwrap(),
                    ))
                    .domain_name("localhost"),
            )
            .unwrap();
        let mut raw = tonic::client::Grpc::new(endpoint.connect().await.unwrap());
        raw.ready().await.unwrap();
        let mut request = tonic::Request::new(Garbage {
            segments: vec![0xff; 4096],
        });
        let token = std::fs::read_to_string(creds.join("token")).unwrap();
        request.metadata_mut().insert(
            "authorization",
            format!("Bearer {}", token.trim()).parse().unwrap(),
        );
        let garbage = raw
            .unary::<_, PushReply, _>(
                request,
                "/rtrl.remote.v1.Relay/PushSamples".parse().unwrap(),
                tonic_prost::ProstCodec::default(),
            )
            .await
            .unwrap_err();
        (garbage, version)
    });
    assert_eq!(garbage.code(), tonic::Code::Internal, "{garbage:?}");
    assert_eq!(
        version.code(),
        tonic::Code::FailedPrecondition,
        "{version:?}"
    );
    assert!(
        version.message().contains("run the same rtrl version"),
        "{version:?}"
    );
    // Still serving, nothing queued from any of it.
    let stats = runtime.block_on(async {
        let mut client =
            connection::connect(&address, &credentials, &remote, Role::Observer, "probe")
                .await
                .unwrap();
        client.stats(StatsRequest {}).await.unwrap().into_inner()
    });
    assert_eq!(stats.batches_in, 0);
    assert_eq!(stats.queued_bytes, 0);
    assert!(relay.terminate(Duration::from_secs(10)).success());
}
