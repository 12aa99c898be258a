//! `rtrl run`: drives a saved policy (through the pure-Rust `policy` crate, with or without
//! libtorch) on the synthetic track, the live game, or an `rtrl sim` window it opens
//! (`--watch`), and prints its laps.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use anyhow::Context;
use capture::{CaptureMethod, WindowCapture};
use clap::Args;
use env::{Env, LiveConfig, LiveProfile, LiveRacing, RealTimeEnv};
use learn::run_folder::{CONFIG_KEY, POLICY_FILE, limit_lap_time};
use learn::{EpisodeReport, Evaluation, LapSummary, evaluate_until};
use policy::{Policy, PolicyFile};
use tracks::game::WINDOW_TITLE;

use crate::config::Config;

#[derive(Args, Debug)]
pub struct RunArgs {
    /// A policy file (`policy.safetensors` of a run folder, or the folder).
    #[arg(long)]
    policy: PathBuf,
    /// Laps to drive.
    #[arg(long, default_value_t = 1)]
    episodes: usize,
    /// Overrides the training config's `[sim] track`.
    #[arg(long)]
    track: Option<String>,
    /// Drive the live game (this machine's `[live]` config) instead of the synthetic env.
    #[arg(long)]
    live: bool,
    /// With --live: overrides `[live] profile` (sim or trackmania).
    #[arg(long, requires = "live")]
    profile: Option<LiveProfile>,
    /// Open an `rtrl sim` window on the policy's track and drive it live there (keep the
    /// window focused: it gets the keys); the window closes when the laps are done.
    #[arg(long, conflicts_with_all = ["live", "profile"])]
    watch: bool,
    /// One JSON object per lap, then the summary.
    #[arg(long)]
    json: bool,
}

/// Drives a saved policy: the observation settings are the policy's own training config;
/// `[live]` and `[keyboard]` are this machine's (`--config`, flags). Acting runs on the CPU.
pub fn run(args: RunArgs, local: &Config) -> anyhow::Result<()> {
    let path = if args.policy.is_dir() {
        args.policy.join(POLICY_FILE)
    } else {
        args.policy.clone()
    };
    let file = PolicyFile::read(&path)?;
    let mut config = Config::parse(file.metadata(CONFIG_KEY)?)
        .with_context(|| format!("the training config stored in {}", path.display()))?;
    if let Some(track) = &args.track {
        config.sim.track = track.clone();
    }
    let mut live = local.live.clone();
    if let Some(profile) = args.profile {
        live.profile = profile;
    }
    // Opened before the Ctrl-C handler: the window is this command's child, closed (by PID)
    // when `_window` drops, on every exit path.
    let _window = if args.watch {
        let window = SimWindow::open(&config.sim.track)?;
        live = LiveConfig {
            profile: LiveProfile::Sim,
            telemetry: window.telemetry.clone(),
            track: config.sim.track.clone(),
            path: None,
            window: None,
            ..live
        };
        Some(window)
    } else {
        None
    };
    let live_game = args.live || args.watch;
    // Ctrl-C and SIGTERM end the lap being driven: the env is dropped at once, and with it
    // every key it held.
    let stop = crate::stop::stop_flag()?;
    let (driven, live_loop) = if live_game {
        let racing = config.racing();
        let interface = LiveRacing::connect(&live, &racing, &local.keyboard)?;
        let mut env = RealTimeEnv::new(interface, racing.timing.clone())?;
        let driven = drive(&mut env, &file.policy, args.episodes, stop)?;
        (driven, Some(env.benchmarks().report()))
    } else {
        let mut env = config.evaluation().make_env(config.seed)?;
        (drive(&mut env, &file.policy, args.episodes, stop)?, None)
    };
    if let Some(lap) = driven.stopped_during {
        eprintln!("stopped during lap {}: every key is up", lap + 1);
        if driven.laps.is_empty() {
            return Ok(());
        }
    }
    let reports: Vec<EpisodeReport> = driven.laps.into_iter().map(|e| e.report).collect();
    print_laps(&reports, args.json)?;
    let (track, limit) = match (live_game, live.profile) {
        (false, _) => (config.world_name(), config.limit_lap_time()),
        (true, LiveProfile::Sim) => (live.track.clone(), limit_lap_time(&live.track)),
        (true, LiveProfile::Trackmania) => {
            let map = live.map.clone().unwrap_or_else(|| "TrackMania".into());
            (map, None)
        }
    };
    let summary = LapSummary {
        live_loop,
        ..LapSummary::new(&track, limit, &reports)
    };
    if args.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        println!("{summary}");
        if let Some(live_loop) = &summary.live_loop {
            println!("live loop: {}", live_loop.line());
        }
    }
    Ok(())
}

/// An `rtrl sim` window this process started (`rtrl run --watch`), closed when dropped.
struct SimWindow {
    child: Child,
    /// Where it serves telemetry.
    telemetry: String,
}

impl SimWindow {
    /// Starts `rtrl sim --track TRACK --port 0`, reads the telemetry address it prints, and
    /// waits (up to 10 s) until its window is on the screen, ready to be captured.
    fn open(track: &str) -> anyhow::Result<Self> {
        let exe = std::env::current_exe().context("finding the rtrl binary")?;
        let mut child = Command::new(exe)
            .args(["sim", "--track", track, "--port", "0"])
            .stdout(Stdio::piped())
            .spawn()
            .context("starting the rtrl sim window")?;
        let mut line = String::new();
        let stdout = child.stdout.take().expect("piped stdout");
        let read = BufReader::new(stdout).read_line(&mut line);
        let mut window = Self {
            child,
            telemetry: String::new(),
        };
        read.context("reading the rtrl sim window's first line")?;
        window.telemetry = line
            .trim()
            .rsplit_once("telemetry on ")
            .map(|(_, address)| address.to_owned())
            .with_context(|| format!("rtrl sim did not start (it printed {line:?})"))?;
        let deadline = Instant::now() + Duration::from_secs(10);
        while let Err(error) = WindowCapture::open(WINDOW_TITLE, None, CaptureMethod::Auto) {
            if Instant::now() > deadline {
                return Err(error).context("the rtrl sim window did not appear within 10 s");
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        Ok(window)
    }
}

impl Drop for SimWindow {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The laps `rtrl run` drove to their end, and the one it was stopped during (0-based).
pub struct Driven {
    pub laps: Vec<Evaluation>,
    pub stopped_during: Option<usize>,
}

/// `episodes` deterministic laps of `policy`, lap k from reset seed k (so `rtrl run` repeats
/// the final evaluation of `rtrl train`), until `stop` is raised.
pub fn drive<E: Env>(
    env: &mut E,
    policy: &Policy,
    episodes: usize,
    stop: &AtomicBool,
) -> anyhow::Result<Driven> {
    let input = policy::InputShape::from(&env.observation_space());
    policy
        .shape()
        .check_fits(&input, env.action_space().dim)
        .map_err(|e| {
            anyhow::anyhow!(
                "{}: the policy file's stored config does not make the observations its actor \
                 was trained on (edited, or written by another rtrl)",
                e.0
            )
        })?;
    let mut laps = Vec::with_capacity(episodes);
    for k in 0..episodes {
        let Some(mut evaluation) = evaluate_until(env, |o| policy.act(o), Some(k as u64), stop)?
        else {
            return Ok(Driven {
                laps,
                stopped_during: Some(k),
            });
        };
        evaluation.report.episode = k as u64;
        laps.push(evaluation);
    }
    Ok(Driven {
        laps,
        stopped_during: None,
    })
}

fn print_laps(reports: &[EpisodeReport], json: bool) -> anyhow::Result<()> {
    for report in reports {
        if json {
            println!("{}", serde_json::to_string(report)?);
        } else {
            println!(
                "lap {}: {} (return {:.1}, {} steps)",
                report.episode + 1,
                match (report.finished, report.lap_time) {
                    (true, Some(lap)) => format!("finished in {lap:.2} s"),
                    _ => "did not finish".into(),
                },
                report.episode_return,
                report.length
            );
        }
    }
    Ok(())
}
