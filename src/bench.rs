//! `rtrl bench`: time the real-time loop at several rates with a scripted world, the live loop
//! on the `rtrl sim` window (step and continuous capture), the synthetic env's steps per
//! second, learning and remote training.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use agent::env::sim::RacingSettings;
use agent::env::{
    CaptureTiming, Delays, Env, EnvError, ImageShape, LiveConfig, LiveRacing, LoopReport,
    Observation, ObservationSpace, ObserveReport, Pipeline, RealTimeConfig, RealTimeEnv,
    RealTimeInterface, ScriptedWorld, SimEnv, follow_the_gap,
};
use agent::learn::{
    Algorithm, InputShape, Learner, LearnerConfig, ReplayMemory, Transition, build_learner,
};
use anyhow::Context;
use capture::WindowError;
use clap::Args;
use control::KeyboardConfig;
use indicatif::{ProgressBar, ProgressStyle};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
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
    /// Remote training on loopback: samples/s from workers to the trainer through a TLS relay,
    /// and the latency of a weight broadcast, lidar and images.
    #[arg(long)]
    remote: bool,
    /// Updates timed by --learn.
    #[arg(long, default_value_t = 500)]
    updates: usize,
    /// One JSON object per result.
    #[arg(long)]
    json: bool,
}

pub fn run(args: BenchArgs, config: &Config) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.real_time_loop || args.live || args.env || args.learn || args.remote,
        "say what to time: --loop (the real-time loop), --live (the loop on the rtrl sim \
         window), --env (the synthetic env), --learn (SAC updates), --remote (samples and \
         weights through a relay)"
    );
    anyhow::ensure!(
        args.hz.iter().all(|&hz| hz > 0.0 && hz <= 10_000.0) && args.steps >= 2,
        "--hz takes rates from 0 to 10000 and --steps at least 2"
    );
    let stop: &'static AtomicBool = Box::leak(Box::new(AtomicBool::new(false)));
    ctrlc::set_handler(|| stop.store(true, Ordering::Relaxed))
        .context("installing the Ctrl-C handler")?;
    if args.env {
        bench_sim_env(config, &args)?;
    }
    if args.learn {
        bench_learn(config, &args)?;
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
/// while a policy of the config's networks (untrained) infers on every observation.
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
    tch::set_num_threads(1);
    for (hz, capture) in LIVE_RUNS {
        let interface = connect_when_shown(&live, &racing, &config.keyboard)?;
        let timing = RealTimeConfig {
            capture,
            ..config.real_time.at_rate(hz)
        };
        let mut env = RealTimeEnv::new(interface, timing.clone())?;
        let learner = build_learner(
            &env.observation_space(),
            env.action_space().dim,
            config.learner.clone(),
            tch::Device::Cpu,
        )
        .map_err(anyhow::Error::msg)?;
        drive(&mut env, args, &timing, Some(&*learner), stop)?;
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
    policy: Option<&dyn Learner>,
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
            policy.act(&observation, true);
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
fn bench_learn(config: &Config, args: &BenchArgs) -> anyhow::Result<()> {
    const ACTION: usize = 3;
    const WINDOW: usize = 4;
    let device = config.device.resolve().context("choosing the device")?;
    // The lidar observation (83 floats); for DCAC plus a delayed env's 4-action buffer and
    // one-hot ω and κ, as DelayedEnv lays it out; the image observation of SimEnv.
    let lidar = ObservationSpace::floats(&[("speed", 1), ("lidar", 76), ("actions", 6)]);
    let delayed = lidar
        .clone()
        .and("actions", WINDOW * ACTION)
        .and("omega", 3)
        .and("kappa", 4);
    let images = ObservationSpace::floats(&[("speed", 1), ("gear", 1), ("rpm", 1), ("actions", 6)])
        .with_images(ImageShape { depth: 4, side: 64 });
    // The same settings as benches/update_pytorch.py: fixed α = 1.
    let base = LearnerConfig {
        alpha: 1.0,
        learn_alpha: false,
        ..LearnerConfig::default()
    };
    let cnn_updates = (args.updates / 100).max(3);
    for (name, algorithm, space, updates) in [
        ("sac", Algorithm::Sac, lidar, args.updates),
        ("dcac", Algorithm::Dcac, delayed, args.updates),
        ("sac-cnn", Algorithm::Sac, images, cnn_updates),
    ] {
        tch::manual_seed(config.seed as i64);
        let learner_config = LearnerConfig {
            algorithm,
            ..base.clone()
        };
        let (batch, hidden) = (learner_config.batch_size, learner_config.hidden.clone());
        let mut learner =
            build_learner(&space, ACTION, learner_config, device).map_err(anyhow::Error::msg)?;
        let memory = random_memory(&space, ACTION, config.seed);
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed + 1);
        let samples = 200;
        let started = Instant::now();
        for _ in 0..samples {
            memory.sample(batch, &mut rng, device);
        }
        let sample_us = started.elapsed().as_secs_f64() * 1e6 / f64::from(samples);
        // Inference as the real-time loop does it: one observation, the policy's mode.
        let observation = random_observation(&space, &mut rng);
        let acts = 200;
        let started = Instant::now();
        for _ in 0..acts {
            learner.act(&observation, true);
        }
        let act_us = started.elapsed().as_secs_f64() * 1e6 / f64::from(acts);
        for _ in 0..updates.min(20) {
            learner.update(&memory, &mut rng);
        }
        let started = Instant::now();
        for _ in 0..updates {
            learner.update(&memory, &mut rng);
        }
        let per_second = updates as f64 / started.elapsed().as_secs_f64();
        let window = if algorithm == Algorithm::Dcac {
            WINDOW
        } else {
            1
        };
        if args.json {
            println!(
                "{}",
                json!({"learn": name, "observation": space.to_string(), "action": ACTION,
                       "window": window, "batch": batch, "hidden": hidden,
                       "device": format!("{device:?}"), "updates": updates,
                       "updates_per_second": per_second, "sample_us": sample_us,
                       "act_us": act_us,
                       "memory_bytes_per_step": memory.memory_bytes() / MEMORY_STEPS})
            );
        } else {
            println!(
                "{name} update ({space} → {hidden:?}, batch {batch}, window {window}) on \
                 {device:?}: {per_second:.1} updates/s; sampling a batch {sample_us:.0} µs; \
                 acting {act_us:.0} µs; memory {} bytes a step",
                memory.memory_bytes() / MEMORY_STEPS
            );
        }
    }
    Ok(())
}

/// Steps in the memories `rtrl bench --learn` samples from.
const MEMORY_STEPS: usize = 10_000;

fn random_floats(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
}

/// A random observation of `space`; its image stack is one random frame repeated, as at a
/// reset.
fn random_observation(space: &ObservationSpace, rng: &mut ChaCha8Rng) -> Observation {
    Observation {
        floats: random_floats(rng, space.float_len()),
        images: space.images.map(|shape| {
            let frame: Vec<u8> = (0..shape.side * shape.side).map(|_| rng.random()).collect();
            frame.repeat(shape.depth)
        }),
    }
}

/// The observation after `previous`: new floats, the stack moved on by one random frame.
fn next_observation(
    space: &ObservationSpace,
    rng: &mut ChaCha8Rng,
    previous: &Observation,
) -> Observation {
    let fresh = random_observation(space, rng);
    let images = previous
        .images
        .as_ref()
        .zip(space.images)
        .map(|(stack, shape)| {
            let frame_len = shape.side * shape.side;
            [
                &stack[frame_len..],
                &fresh.images.as_ref().expect("a stack")[..frame_len],
            ]
            .concat()
        });
    Observation {
        floats: fresh.floats,
        images,
    }
}

/// [`MEMORY_STEPS`] random steps in episodes of 200, with random delays; image stacks move on
/// by one random frame a step, as an env's do.
fn random_memory(space: &ObservationSpace, action_dim: usize, seed: u64) -> ReplayMemory {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut memory = ReplayMemory::new(MEMORY_STEPS, InputShape::from(space), action_dim);
    let mut observation = random_observation(space, &mut rng);
    for k in 0..MEMORY_STEPS {
        let action = random_floats(&mut rng, action_dim);
        let next = next_observation(space, &mut rng, &observation);
        let delays = Delays {
            omega: rng.random_range(0..=2),
            alpha: rng.random_range(1..=3),
            kappa: 0,
        };
        let end = k % 200 == 199;
        memory.push(&Transition {
            observation: &observation,
            action: &action,
            reward: f64::from(action[0]),
            next_observation: &next,
            terminal: false,
            end,
            delays: Some(delays),
        });
        observation = if end {
            random_observation(space, &mut rng)
        } else {
            next
        };
    }
    memory
}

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
