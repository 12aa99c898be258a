//! `rtrl`: the command line. Wiring only: every capability lives in a workspace crate.

mod bench;
mod bench_remote;
mod config;
mod keys;
mod observe;
mod plot;
mod record;
mod remote;
mod sim;
mod train;
mod train_live;

use std::path::PathBuf;

use agent::device::DeviceChoice;
use agent::torch_check::{self, FitReport};
use anyhow::Context;
use clap::{Parser, Subcommand};
use config::Config;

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
    Train(train::TrainArgs),
    /// Drive a saved policy for some laps and print lap times and finishes.
    Run(train::RunArgs),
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
    /// The relay of remote training: workers and the trainer both connect to it (TLS, token).
    Serve(remote::ServeArgs),
    /// Learn from the samples of remote workers and broadcast the policy to them.
    Trainer(remote::TrainerArgs),
    /// Drive an env (synthetic or live) for a remote trainer: samples out, weights in.
    Worker(remote::WorkerArgs),
}

/// Full-batch Adam steps of the libtorch learning check.
const CHECK_STEPS: usize = 600;

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let config = effective_config(&cli)?;
    match cli.command {
        Command::Train(args) => train::train(args, &config)?,
        Command::Run(args) => train::run(args, &config)?,
        Command::Plot(args) => plot::run(args)?,
        Command::Doctor { json } => {
            let report = run_check(&config)?;
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                print_report(&report);
            }
        }
        Command::Config => print!("{}", config.to_toml()),
        Command::Sim(args) => sim::run(args)?,
        Command::Check(args) => observe::check(args, &config)?,
        Command::Replay(args) => observe::replay(args, &config)?,
        Command::Capture(args) => observe::capture(args)?,
        Command::Record(args) => record::run(args, &config)?,
        Command::Keys(args) => keys::run(args, &config.keyboard)?,
        Command::Bench(args) => bench::run(args, &config)?,
        Command::Serve(args) => remote::serve(args, &config)?,
        Command::Trainer(args) => remote::trainer(args, &config)?,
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

fn run_check(config: &Config) -> anyhow::Result<FitReport> {
    let device = config.device.resolve().context("choosing the device")?;
    tracing::info!(?device, "fitting a 2-64-64-1 MLP with Adam");
    let seed = i64::try_from(config.seed).context("seed must be below 2^63")?;
    let report = torch_check::fit_regression(device, seed, CHECK_STEPS);
    anyhow::ensure!(
        report.final_loss.is_finite() && report.loss_reduction() > 10.0,
        "libtorch runs but did not learn: loss {:.4} → {:.4}",
        report.initial_loss,
        report.final_loss
    );
    Ok(report)
}

fn print_report(report: &FitReport) {
    println!(
        "libtorch OK on {} (CUDA available: {}): regression loss {:.4} → {:.6} in {} Adam steps, {:.0}× smaller",
        report.device,
        report.cuda_available,
        report.initial_loss,
        report.final_loss,
        report.steps,
        report.loss_reduction()
    );
}
