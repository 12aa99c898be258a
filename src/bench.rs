//! `rtrl bench`: time the real-time loop at several rates with a scripted world, the live loop
//! on the `rtrl sim` window (step and continuous capture), the synthetic env's steps per
//! second, learning and remote training.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};

use rand::SeedableRng;
use std::time::{Duration, Instant};

use anyhow::Context;
use capture::WindowError;
use clap::Args;
use control::KeyboardConfig;
use env::sim::RacingSettings;
use env::{
    CaptureTiming, Env, EnvError, LiveConfig, LiveRacing, LoopReport, ObserveReport, Pipeline,
    RealTimeConfig, RealTimeEnv, RealTimeInterface, ScriptedWorld, SimEnv, follow_the_gap,
};
use indicatif::{ProgressBar, ProgressStyle};
use policy::{Policy, PolicyShape};
use serde_json::json;
use tracks::Autopilot;

use crate::config::Config;

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Time the real-time loop at each rate of --hz with a scripted world (the loop's own
    /// timing, nothing captured).
    #[arg(long = "loop")]
    real_time_loop: bool,
    /// Rates for --loop, Hz.
    #[arg(long, value_delimiter = ',', default_value = "20,50,100,200")]
    hz: Vec<f64>,
    /// Steps per rate for --loop and --live.
    #[arg(long, default_value_t = 1000)]
    steps: usize,
    /// The live loop on the `rtrl sim` window it starts (needs an X display): 20 Hz with the
    /// capture at a step's offset, then 50 and 100 Hz with continuous capture — period, start
    /// jitter, observation age, timeouts, and the window capture, lidar, inference (a policy
    /// of the config's networks) and control times.
    #[arg(long)]
    live: bool,
    /// Steps per second of the synthetic env (lidar and images) with the autopilot driving.
    #[arg(long)]
    env: bool,
    /// Learning: replay-memory sampling, inference on one observation, SAC updates (lidar MLP
    /// of 83 inputs, 2 × 256, and the image CNN), DCAC updates (K = 4); batch 256, on
    /// `--device`.
    #[arg(long)]
    learn: bool,
    /// Remote training on loopback: samples/s from workers to the trainer through `rtrl
    /// serve`'s NATS server over TLS, and the latency of a weight broadcast, lidar and images.
    #[arg(long)]
    remote: bool,
    /// Updates timed by --learn.
    #[arg(long, default_value_t = 500)]
    updates: usize,
    /// Which updates --learn times (default all): one alone times a lone learner in a fresh
    /// process.
    #[arg(long = "update", value_enum, value_delimiter = ',')]
    update_kinds: Vec<UpdateKind>,
    /// One JSON object per result.
    #[arg(long)]
    json: bool,
}

/// The updates `--learn` times, in its order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum UpdateKind {
    /// SAC's MLP update through libtorch's autograd (`handwritten_update = false`).
    SacAutograd,
    /// SAC's MLP update, hand-written.
    Sac,
    /// REDQ: 10 critics, a random 2 in each target.
    Redq,
    /// DCAC, K = 4.
    Dcac,
    /// SAC with the image CNN.
    SacCnn,
}

pub fn run(args: BenchArgs, config: &Config) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.real_time_loop || args.live || args.env || args.learn || args.remote,
        "say what to time: --loop (the real-time loop), --live (the loop on the rtrl sim \
         window), --env (the synthetic env), --learn (SAC updates), --remote (samples and \
         weights through NATS)"
    );
    anyhow::ensure!(
        args.hz.iter().all(|&hz| hz > 0.0 && hz <= 10_000.0) && args.steps >= 2,
        "--hz takes rates from 0 to 10000 and --steps at least 2"
    );
    let stop = crate::stop::stop_flag()?;
    if args.env {
        bench_sim_env(config, &args)?;
    }
    if args.learn {
        #[cfg(feature = "torch")]
        crate::bench_learn::run(config, args.updates, &args.update_kinds, args.json)?;
        #[cfg(not(feature = "torch"))]
        return Err(crate::no_torch::needs_libtorch("bench --learn"));
    }
    if args.remote {
        crate::bench_remote::run(config, args.json)?;
    }
    if args.real_time_loop {
        for &hz in &args.hz {
            let (world, _log) = ScriptedWorld::new(vec![0.0; 3]);
            let timing = config.real_time.at_rate(hz);
            let mut env = RealTimeEnv::new(world, timing.clone())?;
            drive(&mut env, &args, &timing, None, stop)?;
            report(&args, "scripted", &timing, env.benchmarks().report(), None);
        }
    }
    if args.live {
        bench_live(config, &args, stop)?;
    }
    Ok(())
}

/// The rates and capture modes `--live` times.
const LIVE_RUNS: [(f64, CaptureTiming); 3] = [
    (20.0, CaptureTiming::Step),
    (50.0, CaptureTiming::Continuous),
    (100.0, CaptureTiming::Continuous),
];

/// The live loop on a `rtrl sim` window started for it, driven by the gap-following driver
/// while a policy of the config's networks (untrained, pure Rust as `rtrl run` drives)
/// infers on every observation.
fn bench_live(config: &Config, args: &BenchArgs, stop: &AtomicBool) -> anyhow::Result<()> {
    anyhow::ensure!(
        std::env::var_os("DISPLAY").is_some(),
        "--live needs an X display for the rtrl sim window (`./x test` starts Xvfb; or run \
         `Xvfb :99 & openbox &` and set DISPLAY=:99)"
    );
    let sim = SimProcess::start()?;
    let live = LiveConfig {
        telemetry: sim.address.clone(),
        ..config.live.clone()
    };
    let racing = config.racing();
    for (hz, capture) in LIVE_RUNS {
        let interface = connect_when_shown(&live, &racing, &config.keyboard)?;
        let timing = RealTimeConfig {
            capture,
            ..config.real_time.at_rate(hz)
        };
        let mut env = RealTimeEnv::new(interface, timing.clone())?;
        let space = env.observation_space();
        let shape = PolicyShape {
            observation_dim: space.float_len(),
            images: space.images,
            action_dim: env.action_space().dim,
            hidden: config.learner.hidden.clone(),
            cnn: config.learner.cnn.clone(),
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(config.seed);
        let policy = Policy::untrained(shape, &mut rng)?;
        drive(&mut env, args, &timing, Some(&policy), stop)?;
        let parts = env.interface().timings().report();
        report(
            args,
            "live sim",
            &timing,
            env.benchmarks().report(),
            Some(parts),
        );
    }
    Ok(())
}

/// Connects to the sim window, giving the window manager up to 5 s to show it.
fn connect_when_shown(
    live: &LiveConfig,
    racing: &RacingSettings,
    keyboard: &KeyboardConfig,
) -> anyhow::Result<LiveRacing> {
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        match LiveRacing::connect(live, racing, keyboard) {
            Err(EnvError::Window(WindowError::NotFound { .. })) if Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(100));
            }
            result => return Ok(result?),
        }
    }
}

/// Runs `steps` steps (resetting at episode ends) with the gap-following driver; `policy`, when
/// given, also acts on every observation (its action unused), as inference would.
fn drive<I: RealTimeInterface>(
    env: &mut RealTimeEnv<I>,
    args: &BenchArgs,
    timing: &RealTimeConfig,
    policy: Option<&Policy>,
    stop: &AtomicBool,
) -> anyhow::Result<()> {
    let space = env.observation_space();
    let lidar = space
        .segments
        .iter()
        .find(|s| s.name == "lidar")
        .map(|s| s.len);
    let bar = ProgressBar::new(args.steps as u64).with_style(
        ProgressStyle::with_template("{msg} {bar:30} {pos}/{len} steps").expect("a valid template"),
    );
    bar.set_message(format!(
        "{} Hz {:?}",
        1.0 / timing.time_step,
        timing.capture
    ));
    let (mut observation, _) = env.reset(None)?;
    for _ in 0..args.steps {
        anyhow::ensure!(!stop.load(Ordering::Relaxed), "interrupted");
        if let Some(policy) = policy {
            policy.act(&observation);
        }
        let action = match lidar {
            Some(len) => follow_the_gap(&observation.floats, len / 4, 4, 50.0).to_vec(),
            None => vec![0.0; env.action_space().dim],
        };
        let step = env.step(&action)?;
        observation = if step.done() {
            env.reset(None)?.0
        } else {
            step.observation
        };
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(())
}

fn report(
    args: &BenchArgs,
    world: &str,
    timing: &RealTimeConfig,
    figures: LoopReport,
    parts: Option<ObserveReport>,
) {
    let hz = 1.0 / timing.time_step;
    if args.json {
        let mut result = json!({
            "world": world,
            "hz": hz,
            "capture": timing.capture,
            "nominal_period_ms": timing.time_step * 1e3,
        });
        let fields = [serde_json::to_value(&figures), serde_json::to_value(parts)];
        for value in fields.into_iter().flatten() {
            if let (Some(result), serde_json::Value::Object(more)) = (result.as_object_mut(), value)
            {
                result.extend(more);
            }
        }
        println!("{result}");
    } else {
        let parts = parts.map_or(String::new(), |p| {
            format!(
                " (window {:.2} ms, lidar {:.3} ms)",
                p.window_capture_ms, p.observation_ms
            )
        });
        println!(
            "{world:>9} {hz:>6} Hz {:?}: {}{parts}",
            timing.capture,
            figures.line()
        );
    }
}

fn bench_sim_env(config: &Config, args: &BenchArgs) -> anyhow::Result<()> {
    for pipeline in [Pipeline::Lidar, Pipeline::Images] {
        let settings = RacingSettings {
            pipeline,
            ..config.racing()
        };
        let mut env = SimEnv::new(&config.sim, &settings, config.seed)?;
        let pilot = Autopilot::new(env.world());
        env.reset(None)?;
        let steps = match pipeline {
            Pipeline::Lidar => 50_000,
            Pipeline::Images => 10_000,
        };
        let started = Instant::now();
        for _ in 0..steps {
            let step = env.step(&pilot.act(env.world()).to_array())?;
            if step.done() {
                env.reset(None)?;
            }
        }
        let per_second = steps as f64 / started.elapsed().as_secs_f64();
        let (width, height) = (config.sim.width, config.sim.height);
        if args.json {
            println!(
                "{}",
                json!({"env": "sim", "pipeline": pipeline, "width": width, "height": height,
                       "steps": steps, "steps_per_second": per_second})
            );
        } else {
            println!("SimEnv {pipeline:?} ({width}×{height}): {per_second:.0} steps/s on one core");
        }
    }
    Ok(())
}

/// Times replay-memory sampling, acting on one observation (the live loop's inference), and
/// SAC updates (lidar MLP and image CNN) and DCAC updates (K = 4), sampling included, on
/// memories of random steps with random delays (ω ∈ 0..2, α ∈ 1..3). The CNN update is timed
/// over a hundredth of `--updates` (at least 3).
/// `rtrl sim` as a child process, killed (by PID) when dropped.
struct SimProcess {
    child: Child,
    address: String,
}

impl SimProcess {
    fn start() -> anyhow::Result<Self> {
        let exe = std::env::current_exe().context("finding rtrl's own binary")?;
        let mut child = Command::new(exe)
            .args(["sim", "--port", "0"])
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .context("starting rtrl sim")?;
        let mut line = String::new();
        let stdout = child.stdout.take().context("rtrl sim's output")?;
        let read = BufReader::new(stdout).read_line(&mut line);
        let address = line
            .trim()
            .rsplit_once("telemetry on ")
            .map(|(_, address)| address.to_owned());
        let mut process = Self {
            child,
            address: String::new(),
        };
        match (read, address) {
            (Ok(_), Some(address)) => {
                process.address = address;
                Ok(process)
            }
            _ => {
                anyhow::bail!("rtrl sim did not start (printed {line:?}); is DISPLAY an X server?")
            }
        }
    }
}

impl Drop for SimProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
