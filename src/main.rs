//! `rtrl`: the command line. Wiring only: every capability lives in a workspace crate.

mod bench;
#[cfg(feature = "torch")]
mod bench_floor;
#[cfg(feature = "torch")]
mod bench_learn;
mod bench_remote;
mod config;
mod keys;
#[cfg(not(feature = "torch"))]
mod no_torch;
mod observe;
mod plot;
#[cfg(feature = "torch")]
mod progress;
mod record;
mod remote;
mod run;
mod sim;
mod stop;
#[cfg(feature = "torch")]
mod train;
#[cfg(feature = "torch")]
mod train_live;
#[cfg(feature = "torch")]
mod trainer;

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use config::Config;
use learn::device::DeviceChoice;

#[derive(Parser)]
#[command(
    name = "rtrl",
    version,
    about = "Learns to drive racing games from pixels, in real time"
)]
struct Cli {
    /// TOML config file (every key optional; see `rtrl config`).
    #[arg(long, global = true, env = "RTRL_CONFIG")]
    config: Option<PathBuf>,
    /// Overrides `device` of the config: auto, cpu, cuda or cuda:N.
    #[arg(long, global = true)]
    device: Option<DeviceChoice>,
    /// Overrides `seed` of the config.
    #[arg(long, global = true)]
    seed: Option<u64>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train a driver with SAC on the synthetic track (default: lidar, classic) into a run folder.
    Train(TrainArgs),
    /// Drive a saved policy for some laps and print lap times and finishes.
    Run(run::RunArgs),
    /// Learning curves and the best lap's map of a training run, as PNG.
    Plot(plot::PlotArgs),
    /// Check this installation: libtorch links, CUDA is seen, a small network learns.
    Doctor {
        /// Print the report as one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Print the effective config (defaults, then the file, then flags) as TOML.
    Config,
    /// Play or host the synthetic game: a real-time `rtrl-sim` window and its telemetry server.
    Sim(sim::SimArgs),
    /// The lidar of one PNG frame (values and a picture), or of a live window, continuously.
    Check(observe::CheckArgs),
    /// The observation pipeline over a recorded sequence: lidar, stack and each stage's time.
    Replay(observe::ReplayArgs),
    /// Record a window into a sequence folder (PNG frames + frames.jsonl).
    Capture(observe::CaptureArgs),
    /// Record a demonstration lap (the reward's path) from the telemetry feed or the autopilot.
    Record(record::RecordArgs),
    /// Hold an action on the keyboard for a while: check that the game receives rtrl's keys.
    Keys(keys::KeysArgs),
    /// Time the real-time loop (--loop) and the synthetic env (--env).
    Bench(bench::BenchArgs),
    /// The NATS server of remote training (nats-server with a config from `[remote]`): workers
    /// and the trainer both connect to it (TLS, a token per role).
    Serve(remote::ServeArgs),
    /// Learn from the samples of remote workers and broadcast the policy to them.
    Trainer(TrainerArgs),
    /// Drive an env (synthetic or live) for a remote trainer: samples out, weights in.
    Worker(remote::WorkerArgs),
}

#[cfg(not(feature = "torch"))]
use no_torch::{NoTorchArgs as TrainArgs, NoTorchArgs as TrainerArgs, needs_libtorch};
#[cfg(feature = "torch")]
use {train::TrainArgs, trainer::TrainerArgs};

fn main() -> anyhow::Result<()> {
    // Updates reuse the memory they free instead of faulting it in again (learn::allocator).
    let _ = learn::allocator::keep_freed_memory();
    // Window sizes and captured pixels in physical pixels, whatever the desktop's scaling.
    #[cfg(windows)]
    capture::gdi::declare_dpi_awareness();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,async_nats=warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let config = effective_config(&cli)?;
    match cli.command {
        #[cfg(feature = "torch")]
        Command::Train(args) => train::train(args, &config)?,
        #[cfg(feature = "torch")]
        Command::Doctor { json } => train::doctor(&config, json)?,
        #[cfg(feature = "torch")]
        Command::Trainer(args) => trainer::trainer(args, &config)?,
        #[cfg(not(feature = "torch"))]
        Command::Train(_) => return Err(needs_libtorch("train")),
        #[cfg(not(feature = "torch"))]
        Command::Doctor { .. } => return Err(needs_libtorch("doctor")),
        #[cfg(not(feature = "torch"))]
        Command::Trainer(_) => return Err(needs_libtorch("trainer")),
        Command::Run(args) => run::run(args, &config)?,
        Command::Plot(args) => plot::run(args)?,
        Command::Config => print!("{}", config.to_toml()),
        Command::Sim(args) => sim::run(args)?,
        Command::Check(args) => observe::check(args, &config)?,
        Command::Replay(args) => observe::replay(args, &config)?,
        Command::Capture(args) => observe::capture(args)?,
        Command::Record(args) => record::run(args, &config)?,
        Command::Keys(args) => keys::run(args, &config.keyboard)?,
        Command::Bench(args) => bench::run(args, &config)?,
        Command::Serve(args) => remote::serve(args, &config)?,
        Command::Worker(args) => remote::worker(args, &config)?,
    }
    Ok(())
}

fn effective_config(cli: &Cli) -> anyhow::Result<Config> {
    let mut config = match &cli.config {
        Some(path) => Config::load(path)?,
        None => Config::default(),
    };
    if let Some(device) = cli.device {
        config.device = device;
    }
    if let Some(seed) = cli.seed {
        config.seed = seed;
    }
    Ok(config)
}
