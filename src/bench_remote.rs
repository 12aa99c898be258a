//! `rtrl bench --remote`: remote training's transport on loopback, through a relay in this
//! process with TLS and a token as in production — samples per second from workers to the
//! trainer (encoded on the worker, decoded on the trainer) and the latency of a weight
//! broadcast, for the lidar and the image pipeline.

use std::sync::Arc;
use std::time::{Duration, Instant};

use env::sim::RacingSettings;
use env::{Env, Pipeline, SimEnv};
use learn::LearnerConfig;
use policy::{InputShape, PolicyShape};
use remote::connection::{self, Client, Credentials, Transport};
use remote::proto::{PullRequest, Role, SampleBatch, WatchRequest};
use remote::samples::OwnedStep;
use remote::{
    RelayHandle, RemoteConfig, SampleDecoder, SampleEncoder, generate_certificate, weights,
};
use serde_json::json;
use tracks::Autopilot;

use crate::config::Config;

/// Workers pushing at once.
const WORKERS: usize = 2;
/// Weight broadcasts timed.
const BROADCASTS: usize = 20;

pub fn run(config: &Config, json_output: bool) -> anyhow::Result<()> {
    let (certificate, key, token) = generate_certificate(&[])?;
    let credentials = Credentials {
        token,
        transport: Transport::Tls {
            certificate,
            key: Some(key),
        },
    };
    let remote = RemoteConfig::default();
    let relay = RelayHandle::start("127.0.0.1:0", &credentials, &remote)?;
    let address = format!("localhost:{}", relay.address.port());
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
        let (per_second, decode_us) = runtime.block_on(stream_samples(
            &address,
            &credentials,
            &remote,
            &batches,
            &decoder,
        ))?;
        let (weights_bytes, latencies) =
            runtime.block_on(broadcast(&address, &credentials, &remote, &shape))?;
        let p50 = latencies[latencies.len() / 2];
        let max = latencies[latencies.len() - 1];
        if json_output {
            println!(
                "{}",
                json!({"remote": pipeline, "workers": WORKERS, "steps": steps,
                       "samples_per_second": per_second,
                       "bytes_per_step": bytes as f64 / steps as f64,
                       "encode_us_per_step": encode_us, "decode_us_per_step": decode_us,
                       "weights_bytes": weights_bytes, "broadcasts": BROADCASTS,
                       "broadcast_ms_p50": p50, "broadcast_ms_max": max})
            );
        } else {
            println!(
                "remote {pipeline:?}: {per_second:.0} samples/s from {WORKERS} workers to the \
                 trainer over TLS ({:.0} bytes a step; encoding {encode_us:.0} µs, decoding \
                 {decode_us:.0} µs a step); weights of {:.1} MB reach {WORKERS} workers in \
                 {p50:.1} ms (p50), {max:.1} ms (max)",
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

async fn client(
    address: &str,
    credentials: &Credentials,
    remote: &RemoteConfig,
    role: Role,
) -> anyhow::Result<Client> {
    Ok(connection::connect(address, credentials, remote, role, "bench").await?)
}

/// Pushes `batches` from [`WORKERS`] connections at once while a trainer connection pulls and
/// decodes them: steps per second end to end, decoding µs per step.
async fn stream_samples(
    address: &str,
    credentials: &Credentials,
    remote: &RemoteConfig,
    batches: &[SampleBatch],
    decoder: &SampleDecoder,
) -> anyhow::Result<(f64, f64)> {
    let total: usize = batches
        .iter()
        .map(|b| b.segments.iter().map(|s| s.steps.len()).sum::<usize>())
        .sum();
    let mut trainer = client(address, credentials, remote, Role::Trainer).await?;
    let mut stream = trainer.pull_samples(PullRequest {}).await?.into_inner();
    let started = Instant::now();
    let batches = Arc::new(batches.to_vec());
    let mut pushers = Vec::new();
    for worker in 0..WORKERS {
        let mut pusher = client(address, credentials, remote, Role::Worker).await?;
        let batches = batches.clone();
        pushers.push(tokio::spawn(async move {
            for batch in batches.iter().skip(worker).step_by(WORKERS) {
                pusher.push_samples(batch.clone()).await?;
            }
            anyhow::Ok(())
        }));
    }
    let (mut received, mut decoding) = (0, Duration::ZERO);
    while received < total {
        let batch = stream
            .message()
            .await?
            .ok_or_else(|| anyhow::anyhow!("the relay ended the sample stream"))?;
        let decode = Instant::now();
        let runs = decoder.decode(&batch)?;
        decoding += decode.elapsed();
        received += runs.iter().map(|r| r.steps.len()).sum::<usize>();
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
/// milliseconds until every one of [`WORKERS`] watchers had it.
async fn broadcast(
    address: &str,
    credentials: &Credentials,
    remote: &RemoteConfig,
    shape: &PolicyShape,
) -> anyhow::Result<(usize, Vec<f64>)> {
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
    let tensors: Vec<_> = policy::untrained_weights(shape, &mut rng)?
        .into_iter()
        .collect();
    let run = rand::random();
    let mut watchers = Vec::new();
    for _ in 0..WORKERS {
        let mut watcher = client(address, credentials, remote, Role::Worker).await?;
        let stream = watcher
            .watch_weights(WatchRequest {
                run,
                have_version: 0,
            })
            .await?
            .into_inner();
        watchers.push(stream);
    }
    let mut publisher = client(address, credentials, remote, Role::Trainer).await?;
    let mut latencies = Vec::new();
    let mut size = 0;
    for version in 1..=BROADCASTS as u64 {
        let message = weights::encode(run, version, shape, &tensors, (version, 0));
        size = prost::Message::encoded_len(&message);
        let started = Instant::now();
        publisher.publish_weights(message).await?;
        for watcher in &mut watchers {
            loop {
                let got = watcher
                    .message()
                    .await?
                    .ok_or_else(|| anyhow::anyhow!("the relay ended the weights stream"))?;
                if got.version == version {
                    break;
                }
            }
        }
        latencies.push(started.elapsed().as_secs_f64() * 1e3);
    }
    latencies.sort_by(f64::total_cmp);
    Ok((size, latencies))
}
