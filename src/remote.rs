//! `rtrl serve` and `rtrl worker`: the NATS server and the workers of training split across
//! machines (`rtrl trainer` is in `trainer.rs`). Wiring only: they live in the `remote` crate.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use env::{LiveRacing, RealTimeEnv};
use learn::run_folder::{write_atomically, write_private};
use remote::nats::{ServerSetup, Tokens, read_token, server_config};
use remote::{
    Credentials, RemoteConfig, Role, WorkerEvent, WorkerLink, WorkerSettings, generate_credentials,
    worker,
};

use crate::config::Config;

/// How to reach the server and be let in: flags over `[remote]`.
#[derive(Args, Debug, Clone)]
pub struct ConnectionArgs {
    /// This peer's token file: the worker token on a worker, the trainer token on the trainer
    /// (overrides `[remote] token_file`; `RTRL_TOKEN` wins over both).
    #[arg(long, value_name = "FILE")]
    pub token_file: Option<PathBuf>,
    /// The server's certificate, PEM (overrides `[remote] cert`).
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
    /// Address to listen on, host:port (overrides `[remote] listen`).
    #[arg(long)]
    listen: Option<String>,
    /// The server's certificate, PEM (overrides `[remote] cert`).
    #[arg(long, value_name = "FILE")]
    cert: Option<PathBuf>,
    /// The server's private key, PEM (overrides `[remote] key`).
    #[arg(long, value_name = "FILE")]
    key: Option<PathBuf>,
    /// The workers' token file (overrides `[remote] worker_token_file`).
    #[arg(long, value_name = "FILE")]
    worker_token_file: Option<PathBuf>,
    /// The trainer's token file (overrides `[remote] trainer_token_file`).
    #[arg(long, value_name = "FILE")]
    trainer_token_file: Option<PathBuf>,
    /// The folder of the server's config and JetStream's files (overrides `[remote] store`).
    #[arg(long, value_name = "DIR")]
    store: Option<PathBuf>,
    /// Plain text instead of TLS: loopback only.
    #[arg(long)]
    insecure: bool,
    /// Write a self-signed certificate, its key and a token per role into DIR, then exit.
    #[arg(long, value_name = "DIR")]
    gen_cert: Option<PathBuf>,
    /// With --gen-cert: a host name or address the certificate is valid for (besides
    /// localhost and 127.0.0.1); repeat for several.
    #[arg(long = "host", value_name = "NAME")]
    hosts: Vec<String>,
}

#[derive(Args, Debug)]
pub struct WorkerArgs {
    /// The NATS server, host:port (overrides `[remote] server`).
    #[arg(long)]
    server: Option<String>,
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

fn given<'a>(flag: &'a Option<PathBuf>, key: &'a Option<PathBuf>) -> Option<&'a Path> {
    flag.as_deref().or(key.as_deref())
}

/// `rtrl serve`: writes the NATS server's config from `[remote]` (the roles' credentials and
/// permissions, TLS, every limit) into the store folder and becomes `nats-server` with it.
pub fn serve(args: ServeArgs, config: &Config) -> anyhow::Result<()> {
    if let Some(dir) = &args.gen_cert {
        return write_credentials(dir, &args.hosts);
    }
    let remote = &config.remote;
    let listen = args.listen.clone().unwrap_or_else(|| remote.listen.clone());
    let token = |flag, key, role: &str| -> anyhow::Result<String> {
        let path = given(flag, key).with_context(|| {
            format!(
                "the {role} token: set [remote] {role}_token_file (or --{role}-token-file); \
                 `rtrl serve --gen-cert DIR` writes one per role"
            )
        })?;
        Ok(read_token(path)?)
    };
    let tokens = Tokens {
        worker: token(&args.worker_token_file, &remote.worker_token_file, "worker")?,
        trainer: token(
            &args.trainer_token_file,
            &remote.trainer_token_file,
            "trainer",
        )?,
    };
    anyhow::ensure!(
        tokens.worker != tokens.trainer,
        "the worker and trainer tokens are the same: a worker could act as the trainer"
    );
    let tls = if args.insecure {
        None
    } else {
        let cert = given(&args.cert, &remote.cert).context(
            "TLS needs the server's certificate and key: set [remote] cert and key (or --cert, \
             --key), make them with `rtrl serve --gen-cert DIR`, or use --insecure on loopback",
        )?;
        let key = given(&args.key, &remote.key)
            .context("the server needs its private key: set [remote] key (or --key)")?;
        for file in [cert, key] {
            std::fs::metadata(file).with_context(|| format!("reading {}", file.display()))?;
        }
        Some((absolute(cert)?, absolute(key)?))
    };
    let store = absolute(args.store.as_deref().unwrap_or(&remote.store))?;
    std::fs::create_dir_all(&store).with_context(|| format!("creating {}", store.display()))?;
    let setup = ServerSetup {
        listen: listen.clone(),
        tls,
        tokens,
        store: store.join("jetstream"),
    };
    let server_file = store.join("nats.conf");
    // It holds both tokens: readable by the owner only.
    write_private(&server_file, server_config(&setup, remote)?.as_bytes())?;
    println!(
        "rtrl serve: NATS on {listen} ({}), messages up to {} MiB, samples kept up to {} MiB, \
         config {}",
        if args.insecure {
            "plain text, loopback"
        } else {
            "TLS"
        },
        remote.max_message_bytes >> 20,
        remote.queue_bytes >> 20,
        server_file.display()
    );
    run_nats_server(&remote.nats_server, &server_file)
}

fn absolute(path: &Path) -> anyhow::Result<PathBuf> {
    std::path::absolute(path).with_context(|| format!("the path {}", path.display()))
}

/// Becomes `nats-server -c FILE` (on Unix the process is replaced: its PID, signals and exit
/// status are the server's).
fn run_nats_server(program: &Path, server_file: &Path) -> anyhow::Result<()> {
    let mut command = std::process::Command::new(program);
    command.arg("-c").arg(server_file);
    let missing = || {
        format!(
            "cannot run {}: install NATS (Debian: sudo apt-get install nats-server) or set \
             [remote] nats_server",
            program.display()
        )
    };
    #[cfg(unix)]
    {
        use std::os::unix::process::CommandExt;
        let error = command.exec();
        Err(anyhow::Error::new(error).context(missing()))
    }
    #[cfg(not(unix))]
    {
        let status = command.status().with_context(missing)?;
        anyhow::ensure!(status.success(), "{} ended: {status}", program.display());
        Ok(())
    }
}

/// `--gen-cert DIR`: server.crt, server.key and a token per role, the key and the tokens
/// readable by the owner only.
fn write_credentials(dir: &Path, hosts: &[String]) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let generated = generate_credentials(hosts)?;
    let files = [
        ("server.crt", generated.certificate, false),
        ("server.key", generated.key, true),
        (
            "worker.token",
            format!("{}\n", generated.tokens.worker),
            true,
        ),
        (
            "trainer.token",
            format!("{}\n", generated.tokens.trainer),
            true,
        ),
    ];
    for (name, _, _) in &files {
        let path = dir.join(name);
        anyhow::ensure!(
            !path.exists(),
            "{} exists: remove it to make new credentials",
            path.display()
        );
    }
    for (name, text, secret) in files {
        let path = dir.join(name);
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
        "wrote {0}/server.crt (valid for {names}), {0}/server.key, {0}/worker.token and \
         {0}/trainer.token.\n\
         server:  rtrl serve --cert {0}/server.crt --key {0}/server.key \
         --worker-token-file {0}/worker.token --trainer-token-file {0}/trainer.token\n\
         trainer: copy server.crt and trainer.token, then --server HOST:4222 --cert server.crt \
         --token-file trainer.token\n\
         workers: copy server.crt and worker.token, then --server HOST:4222 --cert server.crt \
         --token-file worker.token",
        dir.display()
    );
    Ok(())
}

pub fn worker(args: WorkerArgs, config: &Config) -> anyhow::Result<()> {
    let mut remote = config.remote.clone();
    args.connection.apply(&mut remote);
    if let Some(server) = &args.server {
        remote.server = server.clone();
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
    let link = WorkerLink::Nats {
        server: remote.server.clone(),
        credentials: Credentials::load(&remote, Role::Worker, args.connection.insecure)?,
    };
    let server = remote.server.clone();
    let settings = WorkerSettings {
        name: name.clone(),
        config: remote,
        seed: config.seed,
        max_rate: args.max_rate,
        episodes: args.episodes,
        verify_samples: args.verify_samples || cfg!(debug_assertions),
        exploration_correlation: config.train.exploration_correlation,
    };
    let stop = crate::stop::stop_flag()?;
    println!(
        "rtrl worker {name}: {} env, samples through the server at {server}",
        if args.live { "live" } else { "synthetic" },
    );
    let on_event = |event: WorkerEvent<'_>| match event {
        WorkerEvent::Episode(e) => println!(
            "{} {}: return {:.1}, {} steps{} (weights v{})",
            if e.evaluation {
                "evaluation episode"
            } else {
                "episode"
            },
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
            println!("server away ({reason}): driving on, buffering samples")
        }
        WorkerEvent::Connected { steps_while_away } => println!(
            "connected to the server again ({steps_while_away} steps driven while it was away)"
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
        worker::run(&mut env, &settings, link, stop, on_event)?
    } else {
        let mut env = config.make_env(config.seed)?;
        worker::run(&mut env, &settings, link, stop, on_event)?
    };
    println!("rtrl worker {name}: {}", serde_json::to_string(&report)?);
    Ok(())
}
