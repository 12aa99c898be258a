//! `rtrl serve` and `rtrl worker`: the relay and the workers of training split across
//! machines (`rtrl trainer` is in `trainer.rs`). Wiring only: they live in the `remote` crate.

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;

use anyhow::Context;
use clap::Args;
use env::{LiveRacing, RealTimeEnv};
use learn::run_folder::{write_atomically, write_private};
use remote::{
    Credentials, Relay, RemoteConfig, WorkerEvent, WorkerSettings, generate_certificate, worker,
};

use crate::config::Config;

/// Where the relay is and how to trust it: flags over `[remote]`.
#[derive(Args, Debug, Clone)]
pub struct ConnectionArgs {
    /// The token file (overrides `[remote] token_file`; `RTRL_TOKEN` wins over both).
    #[arg(long, value_name = "FILE")]
    pub token_file: Option<PathBuf>,
    /// The relay's certificate, PEM (overrides `[remote] cert`).
    #[arg(long, value_name = "FILE")]
    pub cert: Option<PathBuf>,
    /// Plain text instead of TLS: loopback only.
    #[arg(long)]
    pub insecure: bool,
}

impl ConnectionArgs {
    pub fn apply(&self, remote: &mut RemoteConfig) {
        if let Some(token) = &self.token_file {
            remote.token_file = Some(token.clone());
        }
        if let Some(cert) = &self.cert {
            remote.cert = Some(cert.clone());
        }
    }
}

#[derive(Args, Debug)]
pub struct ServeArgs {
    /// Address to listen on (overrides `[remote] listen`).
    #[arg(long)]
    listen: Option<String>,
    /// The relay's private key, PEM (overrides `[remote] key`).
    #[arg(long, value_name = "FILE")]
    key: Option<PathBuf>,
    /// Write a self-signed certificate, its key and a token into DIR, then exit.
    #[arg(long, value_name = "DIR")]
    gen_cert: Option<PathBuf>,
    /// With --gen-cert: a host name or address the certificate is valid for (besides
    /// localhost and 127.0.0.1); repeat for several.
    #[arg(long = "host", value_name = "NAME")]
    hosts: Vec<String>,
    #[command(flatten)]
    connection: ConnectionArgs,
}

#[derive(Args, Debug)]
pub struct WorkerArgs {
    /// The relay, host:port (overrides `[remote] relay`).
    #[arg(long)]
    relay: Option<String>,
    /// This worker's name in the trainer's reports [default: HOST-PID].
    #[arg(long)]
    name: Option<String>,
    /// Drive the live game (this machine's `[live]` config) instead of the synthetic env.
    #[arg(long)]
    live: bool,
    /// At most this many steps per second (the synthetic env runs as fast as it can).
    #[arg(long, value_name = "HZ")]
    max_rate: Option<f64>,
    /// Stop after this many episodes.
    #[arg(long)]
    episodes: Option<u64>,
    /// Decode every batch again and compare it with its transitions before sending.
    #[arg(long)]
    verify_samples: bool,
    #[command(flatten)]
    connection: ConnectionArgs,
}

pub fn serve(args: ServeArgs, config: &Config) -> anyhow::Result<()> {
    if let Some(dir) = &args.gen_cert {
        return write_certificate(dir, &args.hosts);
    }
    let mut remote = config.remote.clone();
    args.connection.apply(&mut remote);
    if let Some(key) = &args.key {
        remote.key = Some(key.clone());
    }
    let listen = args.listen.unwrap_or_else(|| remote.listen.clone());
    let credentials = Credentials::load(&remote, args.connection.insecure, true)?;
    let runtime = tokio::runtime::Runtime::new().context("starting the relay's runtime")?;
    let stop = crate::stop::stop_flag()?;
    runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind(&listen)
            .await
            .with_context(|| format!("cannot listen on {listen}"))?;
        let address = listener.local_addr()?;
        let relay = Relay::new(&remote);
        println!(
            "rtrl serve: relay on {address} ({}), messages up to {} MiB, queue {} MiB",
            if args.connection.insecure {
                "plain text, loopback"
            } else {
                "TLS"
            },
            remote.max_message_bytes >> 20,
            remote.relay_queue_bytes >> 20
        );
        let report = relay.clone();
        let shutdown = async move {
            while !stop.load(Ordering::Relaxed) {
                tokio::time::sleep(std::time::Duration::from_millis(100)).await;
            }
            let stats = report.stats();
            println!(
                "rtrl serve: stopping; {} batches ({} steps) in, {} out, {} dropped, {} calls refused",
                stats.batches_in,
                stats.steps_in,
                stats.batches_out,
                stats.dropped_batches,
                stats.rejected_calls
            );
        };
        relay.serve(listener, &credentials, &remote, shutdown).await?;
        anyhow::Ok(())
    })
}

/// `--gen-cert DIR`: relay.crt, relay.key and token, the key and token readable by the owner
/// only.
fn write_certificate(dir: &Path, hosts: &[String]) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let (certificate, key, token) = generate_certificate(hosts)?;
    let files = [
        ("relay.crt", certificate, false),
        ("relay.key", key, true),
        ("token", format!("{token}\n"), true),
    ];
    for (name, text, secret) in files {
        let path = dir.join(name);
        anyhow::ensure!(
            !path.exists(),
            "{} exists: remove it to make new credentials",
            path.display()
        );
        if secret {
            write_private(&path, text.as_bytes())?;
        } else {
            write_atomically(&path, text.as_bytes())?;
        }
    }
    let names = ["localhost", "127.0.0.1"]
        .iter()
        .map(|s| s.to_string())
        .chain(hosts.iter().cloned())
        .collect::<Vec<_>>()
        .join(", ");
    println!(
        "wrote {0}/relay.crt (valid for {names}), {0}/relay.key and {0}/token.\n\
         relay:   rtrl serve --cert {0}/relay.crt --key {0}/relay.key --token-file {0}/token\n\
         others:  copy relay.crt and token, then --relay HOST:7700 --cert relay.crt --token-file token",
        dir.display()
    );
    Ok(())
}

pub fn worker(args: WorkerArgs, config: &Config) -> anyhow::Result<()> {
    let mut remote = config.remote.clone();
    args.connection.apply(&mut remote);
    if let Some(relay) = &args.relay {
        remote.relay = relay.clone();
    }
    if let Some(rate) = args.max_rate {
        anyhow::ensure!(
            rate > 0.0 && rate.is_finite(),
            "--max-rate {rate} must be positive"
        );
    }
    let name = args.name.clone().unwrap_or_else(|| {
        let host = std::fs::read_to_string("/etc/hostname")
            .map(|h| h.trim().to_owned())
            .unwrap_or_else(|_| std::env::var("COMPUTERNAME").unwrap_or_else(|_| "worker".into()));
        format!("{host}-{}", std::process::id())
    });
    let settings = WorkerSettings {
        name: name.clone(),
        relay: remote.relay.clone(),
        credentials: Credentials::load(&remote, args.connection.insecure, false)?,
        config: remote,
        seed: config.seed,
        max_rate: args.max_rate,
        episodes: args.episodes,
        verify_samples: args.verify_samples || cfg!(debug_assertions),
    };
    let stop = crate::stop::stop_flag()?;
    println!(
        "rtrl worker {name}: {} env, samples to the relay at {}",
        if args.live { "live" } else { "synthetic" },
        settings.relay
    );
    let on_event = |event: WorkerEvent<'_>| match event {
        WorkerEvent::Episode(e) => println!(
            "episode {}: return {:.1}, {} steps{} (weights v{})",
            e.episode,
            e.episode_return,
            e.length,
            match (e.finished, e.lap_time) {
                (true, Some(lap)) => format!(", finished in {lap:.2} s"),
                _ => String::new(),
            },
            e.policy_version
        ),
        WorkerEvent::Weights { version, updates } => {
            println!("weights v{version} in use ({updates} updates)")
        }
        WorkerEvent::Disconnected(reason) => {
            println!("relay away ({reason}): driving on, buffering samples")
        }
        WorkerEvent::Connected { steps_while_away } => println!(
            "connected to the relay again ({steps_while_away} steps driven while it was away)"
        ),
        WorkerEvent::Dropped { steps, total } => tracing::warn!(
            steps,
            total,
            "the buffer is full: dropped the oldest samples"
        ),
    };
    let report = if args.live {
        let racing = config.racing();
        let interface = LiveRacing::connect(&config.live, &racing, &config.keyboard)?;
        let mut env = RealTimeEnv::new(interface, racing.timing.clone())?;
        worker::run(&mut env, &settings, stop, on_event)?
    } else {
        let mut env = config.make_env(config.seed)?;
        worker::run(&mut env, &settings, stop, on_event)?
    };
    println!("rtrl worker {name}: {}", serde_json::to_string(&report)?);
    Ok(())
}
