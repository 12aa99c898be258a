//! `rtrl bench --remote`: remote training's transport on loopback, through a NATS server run
//! by this binary's `rtrl serve` with TLS, an account per worker and signed weights as in
//! production — samples per second from workers to the trainer (encoded on the worker, stored
//! by the stream through the worker's account, consumed, bounds-checked and decoded by the
//! trainer) and the latency of a signed weight broadcast until every worker has verified it,
//! for the lidar and the image pipeline.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use async_nats::jetstream;
use env::sim::RacingSettings;
use env::{Env, Pipeline, SimEnv};
use learn::LearnerConfig;
use learn::run_folder::write_private;
use policy::{InputShape, PolicyShape};
use prost::Message;
use remote::credentials::{self, Key};
use remote::nats::FeedPosition;
use remote::nats::{self, Connection};
use remote::proto::{SampleBatch, Weights};
use remote::samples::OwnedStep;
use remote::{
    Credentials, RemoteConfig, Role, SampleDecoder, SampleEncoder, Transport, signing, weights,
    wire,
};
use serde_json::json;
use tokio_stream::StreamExt;
use tracks::Autopilot;

use crate::config::Config;

/// Workers pushing at once.
const WORKERS: usize = 2;
/// Weight broadcasts timed.
const BROADCASTS: usize = 20;

/// `rtrl serve` of this binary on a free loopback port, with fresh credentials (the trainer
/// and [`WORKERS`] workers) and store in a temporary folder; killed when dropped.
struct Server {
    process: std::process::Child,
    address: String,
    certificate: std::path::PathBuf,
    trainer: std::path::PathBuf,
    workers: Vec<std::path::PathBuf>,
    _dir: tempfile::TempDir,
}

impl Server {
    fn start(remote: &RemoteConfig) -> anyhow::Result<Self> {
        let dir = tempfile::tempdir()?;
        let names: Vec<String> = (0..WORKERS).map(|k| format!("bench-{k}")).collect();
        let generated = credentials::generate(&[], &names)?;
        let file = |name: &str, text: &str| -> anyhow::Result<std::path::PathBuf> {
            let path = dir.path().join(name);
            write_private(&path, text.as_bytes())?;
            Ok(path)
        };
        let (certificate, key) = generated
            .certificate
            .context("a new set-up's certificate")?;
        let certificate = file("server.crt", &certificate)?;
        let key = file("server.key", &key)?;
        let users = file("users", &generated.users.to_text())?;
        let trainer = file(
            "trainer.credentials",
            generated
                .trainer
                .as_deref()
                .context("the trainer's credentials")?,
        )?;
        let workers = generated
            .workers
            .iter()
            .map(|(name, text)| file(&format!("{name}.credentials"), text))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let port = std::net::TcpListener::bind("127.0.0.1:0")?
            .local_addr()?
            .port();
        let listen = format!("127.0.0.1:{port}");
        let config = dir.path().join("bench.toml");
        std::fs::write(
            &config,
            format!(
                "[remote]\nmax_message_bytes = {}\nqueue_bytes = {}\n",
                remote.max_message_bytes, remote.queue_bytes
            ),
        )?;
        let mut command = std::process::Command::new(std::env::current_exe()?);
        command.arg("--config").arg(&config).arg("serve");
        command
            .args(["--listen", &listen])
            .arg("--cert")
            .arg(&certificate);
        command.arg("--key").arg(&key);
        command.arg("--users").arg(&users);
        command.arg("--store").arg(dir.path().join("store"));
        let process = command
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .context("starting rtrl serve")?;
        let deadline = Instant::now() + Duration::from_secs(20);
        while std::net::TcpStream::connect(&listen).is_err() {
            anyhow::ensure!(
                Instant::now() < deadline,
                "rtrl serve did not listen on {listen} within 20 s (is nats-server installed?)"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        Ok(Self {
            process,
            address: format!("localhost:{port}"),
            certificate,
            trainer,
            workers,
            _dir: dir,
        })
    }

    fn credentials(&self, role: Role, worker: usize) -> anyhow::Result<Credentials> {
        let path = match role {
            Role::Worker => &self.workers[worker],
            Role::Trainer => &self.trainer,
        };
        let transport = Transport::Tls {
            certificate: self.certificate.clone(),
        };
        Ok(Credentials::read(path, role, transport)?)
    }

    /// A connection as the trainer, or as worker `worker`.
    async fn connect(
        &self,
        role: Role,
        worker: usize,
        remote: &RemoteConfig,
    ) -> anyhow::Result<Connection> {
        let credentials = self.credentials(role, worker)?;
        Ok(nats::connect(&self.address, &credentials, remote, "bench").await?)
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.process.kill();
        let _ = self.process.wait();
    }
}

pub fn run(config: &Config, json_output: bool) -> anyhow::Result<()> {
    let remote = RemoteConfig::default();
    let server = Server::start(&remote)?;
    let runtime = tokio::runtime::Runtime::new()?;
    for pipeline in [Pipeline::Lidar, Pipeline::Images] {
        let settings = RacingSettings {
            pipeline,
            ..config.racing()
        };
        let steps = match pipeline {
            Pipeline::Lidar => 20_000,
            Pipeline::Images => 4_000,
        };
        let (batches, encode_us, shape) = encoded_drive(config, &settings, steps, &remote)?;
        let bytes: usize = batches.iter().map(prost::Message::encoded_len).sum();
        let decoder = SampleDecoder::new(
            InputShape {
                floats: shape.observation_dim,
                images: shape.images,
            },
            shape.action_dim,
        );
        let (per_second, decode_us) =
            runtime.block_on(stream_samples(&server, &remote, &batches, &decoder))?;
        let (weights_bytes, latencies) = runtime.block_on(broadcast(&server, &remote, &shape))?;
        let p50 = latencies[latencies.len() / 2];
        let max = latencies[latencies.len() - 1];
        if json_output {
            println!(
                "{}",
                json!({"remote": pipeline, "transport": "nats", "workers": WORKERS,
                       "steps": steps,
                       "samples_per_second": per_second,
                       "bytes_per_step": bytes as f64 / steps as f64,
                       "encode_us_per_step": encode_us, "decode_us_per_step": decode_us,
                       "weights_bytes": weights_bytes, "broadcasts": BROADCASTS,
                       "broadcast_ms_p50": p50, "broadcast_ms_max": max})
            );
        } else {
            println!(
                "remote {pipeline:?}: {per_second:.0} samples/s from {WORKERS} workers to the \
                 trainer through NATS over TLS ({:.0} bytes a step; encoding {encode_us:.0} µs, \
                 decoding {decode_us:.0} µs a step); weights of {:.1} MB reach {WORKERS} \
                 workers in {p50:.1} ms (p50), {max:.1} ms (max)",
                bytes as f64 / steps as f64,
                weights_bytes as f64 / 1e6
            );
        }
    }
    Ok(())
}

/// `steps` steps of the autopilot (with noise) in SimEnv, encoded into batches as a worker
/// does; the encoding time per step; the policy shape of that env.
fn encoded_drive(
    config: &Config,
    settings: &RacingSettings,
    steps: usize,
    remote: &RemoteConfig,
) -> anyhow::Result<(Vec<SampleBatch>, f64, PolicyShape)> {
    let mut env = SimEnv::new(&config.sim, settings, config.seed)?;
    let space = env.observation_space();
    let pilot = Autopilot::new(env.world());
    let mut encoder = SampleEncoder::new("bench", space.images, false);
    let mut batches = Vec::new();
    let mut encoding = Duration::ZERO;
    encoder.start(&env.reset(None)?.0)?;
    for _ in 0..steps {
        let action = pilot.act(env.world()).to_array().to_vec();
        let step = env.step(&action)?;
        let done = step.done();
        let started = Instant::now();
        encoder.push(&OwnedStep {
            action,
            reward: step.reward,
            terminal: step.terminated,
            end: done,
            delays: step.info.delays,
            next: step.observation.clone(),
        })?;
        if done || encoder.steps() >= remote.batch_steps {
            batches.extend(encoder.take_batch(0, None)?);
        }
        encoding += started.elapsed();
        if done {
            encoder.start(&env.reset(None)?.0)?;
        }
    }
    batches.extend(encoder.take_batch(0, None)?);
    let learner = LearnerConfig::default();
    let shape = PolicyShape {
        observation_dim: space.float_len(),
        images: space.images,
        action_dim: env.action_space().dim,
        hidden: learner.hidden,
        cnn: learner.cnn,
    };
    Ok((batches, encoding.as_secs_f64() * 1e6 / steps as f64, shape))
}

/// Publishes `batches` from [`WORKERS`] worker connections at once, each with
/// [`nats::BATCHES_IN_FLIGHT`] on their way before it waits for their acknowledgements, as a
/// worker does, while the trainer's consumer reads and decodes
/// them: steps per second end to end, decoding µs per step.
async fn stream_samples(
    server: &Server,
    remote: &RemoteConfig,
    batches: &[SampleBatch],
    decoder: &SampleDecoder,
) -> anyhow::Result<(f64, f64)> {
    let total: usize = batches
        .iter()
        .map(|b| b.segments.iter().map(|s| s.steps.len()).sum::<usize>())
        .sum();
    let trainer = jetstream::new(server.connect(Role::Trainer, 0, remote).await?.client);
    let consumer = nats::sample_consumer(&trainer, remote, &mut FeedPosition::default())
        .await
        .map_err(anyhow::Error::msg)?;
    let mut messages = consumer.messages().await?;
    let started = Instant::now();
    let batches = Arc::new(batches.to_vec());
    let round: u64 = rand::random();
    let mut pushers = Vec::new();
    for worker in 0..WORKERS {
        let pusher = jetstream::new(server.connect(Role::Worker, worker, remote).await?.client);
        let batches = batches.clone();
        pushers.push(tokio::spawn(async move {
            // This worker's share, sent as a worker sends its outbox.
            let share: Vec<SampleBatch> = batches
                .iter()
                .enumerate()
                .filter(|(i, _)| i % WORKERS == worker)
                .map(|(i, batch)| SampleBatch {
                    sequence: i as u64,
                    ..batch.clone()
                })
                .collect();
            let id = |batch: &SampleBatch| format!("bench-{round:x}-{}", batch.sequence);
            for in_flight in share.chunks(nats::BATCHES_IN_FLIGHT) {
                if let (_, Some(error)) = nats::store_batches(&pusher, in_flight, id).await {
                    anyhow::bail!("publishing samples: {error}");
                }
            }
            anyhow::Ok(())
        }));
    }
    let (mut received, mut decoding) = (0, Duration::ZERO);
    while received < total {
        let message = messages
            .next()
            .await
            .context("the sample feed ended")?
            .map_err(|e| anyhow::anyhow!("the sample feed: {e}"))?;
        let decode = Instant::now();
        let batch = wire::decode_batch(&message.payload).map_err(anyhow::Error::msg)?;
        let runs = decoder.decode(&batch)?;
        decoding += decode.elapsed();
        received += runs.iter().map(|r| r.steps.len()).sum::<usize>();
        message.ack().await.map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    let seconds = started.elapsed().as_secs_f64();
    for pusher in pushers {
        pusher.await??;
    }
    Ok((
        total as f64 / seconds,
        decoding.as_secs_f64() * 1e6 / total as f64,
    ))
}

/// [`BROADCASTS`] publications of a SAC actor of `shape`: its size in bytes and the sorted
/// milliseconds from the trainer's publication until every one of [`WORKERS`] subscribed
/// workers had it.
async fn broadcast(
    server: &Server,
    remote: &RemoteConfig,
    shape: &PolicyShape,
) -> anyhow::Result<(usize, Vec<f64>)> {
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
    let tensors: Vec<_> = policy::untrained_weights(shape, &mut rng)?
        .into_iter()
        .collect();
    let run = rand::random();
    let mut watchers = Vec::new();
    for worker in 0..WORKERS {
        let client = server.connect(Role::Worker, worker, remote).await?.client;
        watchers.push(client.subscribe(nats::WEIGHTS_SUBJECT).await?);
    }
    let trainer = server.credentials(Role::Trainer, 0)?;
    let Key::Signing(key) = &trainer.key else {
        anyhow::bail!("the trainer's credentials hold no signing key");
    };
    let verifying = trainer.weights_key();
    let publisher = jetstream::new(server.connect(Role::Trainer, 0, remote).await?.client);
    let mut latencies = Vec::new();
    let mut size = 0;
    for version in 1..=BROADCASTS as u64 {
        let message = weights::encode(run, version, shape, &tensors, (version, 0));
        size = message.encoded_len();
        let started = Instant::now();
        nats::store_weights(&publisher, &message, key).await?;
        for watcher in &mut watchers {
            loop {
                let got = watcher.next().await.context("the weights feed ended")?;
                signing::verify_weights(&verifying, got.headers.as_ref(), &got.payload)
                    .map_err(anyhow::Error::msg)?;
                if Weights::decode(got.payload)?.version == version {
                    break;
                }
            }
        }
        latencies.push(started.elapsed().as_secs_f64() * 1e3);
    }
    latencies.sort_by(f64::total_cmp);
    Ok((size, latencies))
}
