//! `rtrl serve` and `rtrl worker`: the NATS server and the workers of training split across
//! machines (`rtrl trainer` is in `trainer.rs`). Wiring only: they live in the `remote` crate.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use env::{LiveRacing, RealTimeEnv};
use learn::run_folder::{write_atomically, write_private};
use remote::credentials::{self, GeneratedCredentials, Users};
use remote::server::{ServerSetup, server_config};
use remote::{
    Credentials, RemoteConfig, Role, Transport, WorkerEvent, WorkerLink, WorkerSettings, worker,
};

use crate::config::Config;

/// How to reach the server and be let in: flags over `[remote]`.
#[derive(Args, Debug, Clone)]
pub struct ConnectionArgs {
    /// This peer's credentials file, from `rtrl serve --gen-cert`: the worker's own on a
    /// worker, `trainer.credentials` on the trainer (overrides `[remote] credentials`).
    #[arg(long, value_name = "FILE")]
    pub credentials: Option<PathBuf>,
    /// The server's certificate, PEM (overrides `[remote] cert`).
    #[arg(long, value_name = "FILE")]
    pub cert: Option<PathBuf>,
    /// Plain text instead of TLS: loopback only.
    #[arg(long)]
    pub insecure: bool,
}

impl ConnectionArgs {
    pub fn apply(&self, remote: &mut RemoteConfig) {
        if let Some(credentials) = &self.credentials {
            remote.credentials = Some(credentials.clone());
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
    /// The users file: a line per user the server admits (overrides `[remote] users`).
    #[arg(long, value_name = "FILE")]
    users: Option<PathBuf>,
    /// The folder of the server's config and JetStream's files (overrides `[remote] store`).
    #[arg(long, value_name = "DIR")]
    store: Option<PathBuf>,
    /// Plain text instead of TLS: loopback only.
    #[arg(long)]
    insecure: bool,
    /// Write a set-up into DIR, then exit: a self-signed certificate and its key, the users
    /// file, the trainer's credentials (its token and signing key) and each worker's. On a DIR
    /// that has a set-up, add the --worker names to it.
    #[arg(long, value_name = "DIR")]
    gen_cert: Option<PathBuf>,
    /// With --gen-cert: a host name or address the certificate is valid for (besides
    /// localhost and 127.0.0.1), the one workers dial; repeat for several.
    #[arg(long = "host", value_name = "NAME")]
    hosts: Vec<String>,
    /// With --gen-cert: a worker machine's name (its own user, account and credentials file
    /// NAME.credentials); repeat for several [default: one named "worker"].
    #[arg(long = "worker", value_name = "NAME")]
    workers: Vec<String>,
}

#[derive(Args, Debug)]
pub struct WorkerArgs {
    /// The NATS server, host:port (overrides `[remote] server`).
    #[arg(long)]
    server: Option<String>,
    /// This worker's name in its own logs and hello [default: its credentials' user, the
    /// name the trainer reports it by].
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
        return write_credentials(dir, &args.hosts, &args.workers);
    }
    let remote = &config.remote;
    let listen = args.listen.clone().unwrap_or_else(|| remote.listen.clone());
    let users_file = given(&args.users, &remote.users).context(
        "the users file: set [remote] users (or --users); `rtrl serve --gen-cert DIR` writes one",
    )?;
    let users = Users::read(users_file)?;
    anyhow::ensure!(
        !users.workers.is_empty(),
        "{} admits no worker: add one with `rtrl serve --gen-cert DIR --worker NAME`",
        users_file.display()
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
        std::fs::metadata(cert).with_context(|| format!("reading {}", cert.display()))?;
        // The private key: the owner's alone, or refused with the chmod that fixes it.
        credentials::read_private(key)?;
        Some((absolute(cert)?, absolute(key)?))
    };
    let store = absolute(args.store.as_deref().unwrap_or(&remote.store))?;
    std::fs::create_dir_all(&store).with_context(|| format!("creating {}", store.display()))?;
    let workers = users.workers.len();
    let setup = ServerSetup {
        listen: listen.clone(),
        tls,
        users,
        store: store.join("jetstream"),
    };
    let server_file = store.join("nats.conf");
    // It holds every token: readable by the owner only.
    write_private(&server_file, server_config(&setup, remote)?.as_bytes())?;
    println!(
        "rtrl serve: NATS on {listen} ({}), the trainer and {workers} worker(s), messages up to \
         {} MiB, samples kept up to {} MiB, config {}",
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

const USERS_FILE: &str = "users";
const TRAINER_CREDENTIALS: &str = "trainer.credentials";

/// `--gen-cert DIR`: a new set-up (server.crt, server.key, the users file, trainer.credentials
/// and NAME.credentials per worker), or, where DIR has one, the `workers` added to it. Keys,
/// tokens and credentials are readable by the owner only.
fn write_credentials(dir: &Path, hosts: &[String], workers: &[String]) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let users_file = dir.join(USERS_FILE);
    let adding = users_file.exists();
    let generated = if adding {
        anyhow::ensure!(
            !workers.is_empty(),
            "{} has a set-up: name the workers to add with --worker NAME (a new set-up needs an \
             empty folder)",
            dir.display()
        );
        anyhow::ensure!(
            hosts.is_empty(),
            "{} has a certificate already: --host is for a new set-up",
            dir.display()
        );
        let trainer = Credentials::read(
            &dir.join(TRAINER_CREDENTIALS),
            Role::Trainer,
            Transport::Insecure,
        )?;
        credentials::add_workers(Users::read(&users_file)?, &trainer.weights_key(), workers)?
    } else {
        let workers = if workers.is_empty() {
            vec!["worker".to_string()]
        } else {
            workers.to_vec()
        };
        credentials::generate(hosts, &workers)?
    };
    let GeneratedCredentials {
        certificate,
        users,
        trainer,
        workers,
    } = generated;
    let mut files: Vec<(String, String, bool)> = Vec::new();
    if let Some((certificate, key)) = certificate {
        files.push(("server.crt".into(), certificate, false));
        files.push(("server.key".into(), key, true));
    }
    if let Some(trainer) = trainer {
        files.push((TRAINER_CREDENTIALS.into(), trainer, true));
    }
    for (name, text) in &workers {
        files.push((format!("{name}.credentials"), text.clone(), true));
    }
    for (name, _, _) in &files {
        let path = dir.join(name);
        anyhow::ensure!(
            !path.exists(),
            "{} exists: remove it to make new credentials",
            path.display()
        );
    }
    for (name, text, secret) in &files {
        let path = dir.join(name);
        if *secret {
            write_private(&path, text.as_bytes())?;
        } else {
            write_atomically(&path, text.as_bytes())?;
        }
    }
    // The users file last: a worker is admitted once its credentials exist.
    write_private(&users_file, users.to_text().as_bytes())?;
    let names: Vec<&str> = workers.iter().map(|(name, _)| name.as_str()).collect();
    let d = dir.display();
    if adding {
        println!(
            "added worker(s) {} to {d}/users; restart rtrl serve to admit them.\n\
             each worker: copy server.crt and its NAME.credentials, then \
             --server HOST:4222 --cert server.crt --credentials NAME.credentials",
            names.join(", ")
        );
        return Ok(());
    }
    let hosts = ["localhost", "127.0.0.1"]
        .iter()
        .map(|s| s.to_string())
        .chain(hosts.iter().cloned())
        .collect::<Vec<_>>()
        .join(", ");
    println!(
        "wrote {d}/server.crt (valid for {hosts}), {d}/server.key, {d}/users (the trainer and \
         {workers}), {d}/{TRAINER_CREDENTIALS} and a NAME.credentials per worker.\n\
         server:  rtrl serve --cert {d}/server.crt --key {d}/server.key --users {d}/users\n\
         trainer: copy server.crt and {TRAINER_CREDENTIALS}, then --server HOST:4222 --cert \
         server.crt --credentials {TRAINER_CREDENTIALS}\n\
         workers: copy server.crt and that worker's NAME.credentials (to that machine only), \
         then --server HOST:4222 --cert server.crt --credentials NAME.credentials\n\
         revoke a worker: delete its line in {d}/users and restart rtrl serve",
        workers = names.join(", ")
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
    let credentials = Credentials::load(&remote, Role::Worker, args.connection.insecure)?;
    // The trainer knows a worker by its user (the server tells it); the name labels its logs.
    let name = args
        .name
        .clone()
        .unwrap_or_else(|| credentials.user.clone());
    let link = WorkerLink::Nats {
        server: remote.server.clone(),
        credentials: Box::new(credentials),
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
