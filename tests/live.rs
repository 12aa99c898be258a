//! The live racing env on the real `rtrl sim` window: window capture, key presses and
//! telemetry over loopback, in the real-time loop at 20 Hz; and its startup checks.

use std::io::Read;
use std::net::TcpListener;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use control::KeyboardConfig;
use env::sim::RacingSettings;
use env::{
    Env, EnvError, LiveConfig, LiveProfile, LiveRacing, Pipeline, RealTimeEnv, follow_the_gap,
};

mod common;
use common::{
    Running, Spawned, focus_sim_window, newest_frame, rtrl, shipped_oval_policy, start_sim,
    take_display, telemetry_stream, text, xdotool,
};
#[cfg(feature = "torch")]
use common::{oval_policy, rtrl_on_cpu};

fn live_config(address: &str) -> LiveConfig {
    LiveConfig {
        telemetry: address.to_owned(),
        telemetry_timeout: 3.0,
        ..LiveConfig::default()
    }
}

fn connect(config: &LiveConfig) -> Result<LiveRacing, EnvError> {
    LiveRacing::connect(
        config,
        &RacingSettings::default(),
        &KeyboardConfig::default(),
    )
}

/// Index of the path point nearest to `position`.
fn nearest(points: &[[f64; 3]], position: [f64; 3]) -> usize {
    let distance = |p: &[f64; 3]| (p[0] - position[0]).hypot(p[2] - position[2]);
    (0..points.len())
        .min_by(|&a, &b| distance(&points[a]).total_cmp(&distance(&points[b])))
        .expect("a path has points")
}

#[test]
fn a_scripted_policy_drives_the_sim_window_at_20_hz_for_rewards_equal_to_the_progress() {
    let Some(_display) = take_display() else {
        return;
    };
    let (_sim, address) = start_sim(&[]);
    focus_sim_window();
    let config = live_config(&address);
    let path = config.reference_path().unwrap();
    let settings = RacingSettings::default();
    let mut env = RealTimeEnv::new(connect(&config).unwrap(), settings.timing.clone()).unwrap();
    assert_eq!(env.observation_space().float_len(), 83);
    let (beams, history) = (settings.lidar.beams, settings.lidar.history);
    let mut steps = 0;
    let mut episodes = 0;
    while steps < 200 {
        let (mut observation, info) = env.reset(None).unwrap();
        episodes += 1;
        let first = info.path_index.unwrap();
        let mut total = 0.0;
        let last = loop {
            let action = follow_the_gap(&observation.floats, beams, history, 50.0);
            let step = env.step(&action).unwrap();
            total += step.reward;
            steps += 1;
            if step.done() || steps == 250 {
                break step;
            }
            observation = step.observation;
        };
        let reached = last.info.path_index.unwrap();
        let finish = if last.info.lap_time.is_some() {
            100.0
        } else {
            0.0
        };
        assert!(
            (total - ((reached - first) as f64 / 100.0 + finish)).abs() < 1e-9,
            "episode {episodes}: rewards {total} vs path points {first}..{reached}"
        );
        // The path index the reward reached is where the car is on the path (within 2 m).
        let here = nearest(&path.points, last.info.position.unwrap());
        assert!(
            here.abs_diff(reached) <= 20,
            "car at path point {here}, reward says {reached}"
        );
        eprintln!(
            "episode {episodes}: {steps} steps so far, path points {first}..{reached}, reward \
             {total:.2}, end {:?}",
            last.info.end
        );
        if steps >= 200 {
            assert!(total > 5.0, "the car drove over 50 m of the path: {total}");
        }
    }
    assert!(episodes <= 3, "{episodes} episodes in {steps} steps");
    let benchmarks = env.benchmarks();
    assert_eq!(benchmarks.timeouts, 0, "no time step timed out");
    let period = benchmarks.time_step.mean();
    assert!((period - 0.05).abs() < 0.001, "mean period {period}");
}

#[test]
fn the_image_pipeline_stacks_frames_of_the_256x128_sim_window() {
    let Some(_display) = take_display() else {
        return;
    };
    let (_sim, address) = start_sim(&["--size", "256x128"]);
    focus_sim_window();
    let settings = RacingSettings {
        pipeline: Pipeline::Images,
        ..RacingSettings::default()
    };
    let config = live_config(&address);
    let interface = LiveRacing::connect(&config, &settings, &KeyboardConfig::default()).unwrap();
    let mut env = RealTimeEnv::new(interface, settings.timing.clone()).unwrap();
    let space = env.observation_space();
    assert_eq!(space.float_len(), 3 + 6);
    let (first, _) = env.reset(None).unwrap();
    let stack = first.images.unwrap();
    assert_eq!(stack.len(), 4 * 64 * 64);
    assert_eq!(stack[..4096], stack[3 * 4096..], "reset fills the history");
    let mut last = None;
    for _ in 0..40 {
        last = Some(env.step(&[1.0, 0.0, 0.0]).unwrap());
    }
    let last = last.unwrap();
    let stack = last.observation.images.unwrap();
    assert_ne!(
        stack[..4096],
        stack[3 * 4096..],
        "the car moved between frames"
    );
    let speed = last.observation.floats[0] * 1000.0;
    assert!(speed > 20.0, "gas held for 2 s: {speed} km/h");
    assert_eq!(env.benchmarks().timeouts, 0);
}

#[test]
fn a_missing_window_a_wrong_size_and_a_silent_feed_are_refused_clearly() {
    let Some(_display) = take_display() else {
        return;
    };
    // No sim running: no window.
    let err = connect(&live_config("127.0.0.1:1"))
        .err()
        .expect("no window");
    let text = err.to_string();
    assert!(text.contains("rtrl-sim"), "{text}");

    let (_sim, address) = start_sim(&["--size", "640x360"]);
    focus_sim_window();
    let err = connect(&live_config(&address)).err().expect("wrong size");
    let text = err.to_string();
    assert!(text.contains("640") && text.contains("958"), "{text}");
    drop(_sim);

    let (_sim, _address) = start_sim(&[]);
    focus_sim_window();
    // A feed that accepts connections and says nothing.
    let silent = TcpListener::bind("127.0.0.1:0").unwrap();
    let mut config = live_config(&silent.local_addr().unwrap().to_string());
    config.telemetry_timeout = 1.0;
    let err = connect(&config).err().expect("silent feed");
    let text = err.to_string();
    assert!(text.contains("no fresh telemetry"), "{text}");
}

/// A feed between the sim's telemetry and the env that stops forwarding, its connection kept
/// open: a game whose plugin went quiet.
struct QuietingFeed {
    address: String,
    quiet: std::sync::Arc<std::sync::atomic::AtomicBool>,
}

impl QuietingFeed {
    fn forwarding(upstream: &str) -> Self {
        use std::io::Write;
        use std::sync::atomic::Ordering;
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let address = listener.local_addr().unwrap().to_string();
        let quiet = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (flag, upstream) = (quiet.clone(), upstream.to_owned());
        std::thread::spawn(move || {
            let Ok((mut env_side, _)) = listener.accept() else {
                return;
            };
            let mut sim_side = std::net::TcpStream::connect(upstream).unwrap();
            let mut bytes = [0; 4096];
            while let Ok(n @ 1..) = sim_side.read(&mut bytes) {
                if !flag.load(Ordering::Relaxed) && env_side.write_all(&bytes[..n]).is_err() {
                    return;
                }
            }
        });
        Self { address, quiet }
    }
}

#[test]
fn a_feed_that_goes_quiet_lets_every_key_go_at_once_and_fails_the_step() {
    let Some(_display) = take_display() else {
        return;
    };
    let (_sim, address) = start_sim(&[]);
    focus_sim_window();
    let feed = QuietingFeed::forwarding(&address);
    let mut config = live_config(&feed.address);
    config.telemetry_timeout = 4.0;
    config.telemetry_stale = 0.3;
    let settings = RacingSettings::default();
    let mut env = RealTimeEnv::new(connect(&config).unwrap(), settings.timing.clone()).unwrap();
    let mut window_feed = telemetry_stream(&address);
    env.reset(None).unwrap();
    for _ in 0..20 {
        env.step(&[1.0, -1.0, 0.0]).unwrap();
    }
    assert_eq!(newest_frame(&mut window_feed).gas, 1.0, "driving");

    feed.quiet.store(true, std::sync::atomic::Ordering::Relaxed);
    let quiet_since = Instant::now();
    // How long the window still sees the gas held.
    let gas_up = std::thread::spawn(move || {
        while newest_frame(&mut window_feed).gas != 0.0 {
            if quiet_since.elapsed() > Duration::from_secs(3) {
                return None;
            }
        }
        Some(quiet_since.elapsed())
    });
    let failed = loop {
        match env.step(&[1.0, -1.0, 0.0]) {
            Ok(_) => assert!(
                quiet_since.elapsed() < Duration::from_millis(1500),
                "a step {:.1} s into the silence returned an observation",
                quiet_since.elapsed().as_secs_f64()
            ),
            Err(error) => break error,
        }
    };
    // The keys went up at the first stale frame, long before the step gave up.
    let gas_up = gas_up
        .join()
        .unwrap()
        .expect("the gas is still held 3 s into the silence");
    assert!(gas_up < Duration::from_secs(2), "gas up after {gas_up:?}");
    let text = failed.to_string();
    assert!(text.contains("telemetry"), "{text}");
    eprintln!(
        "quiet feed: gas up after {gas_up:?}, the step failed after {:.1} s: {text}",
        quiet_since.elapsed().as_secs_f64()
    );
}

#[test]
fn trackmania_needs_a_demonstration_path_and_a_corrupt_one_is_named() {
    let config = LiveConfig {
        profile: LiveProfile::Trackmania,
        ..LiveConfig::default()
    };
    let text = config.reference_path().unwrap_err().to_string();
    assert!(
        text.contains("no reference path") && text.contains("rtrl record"),
        "{text}"
    );
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("map.path.json");
    std::fs::write(&file, "{ not json").unwrap();
    let config = LiveConfig {
        path: Some(file),
        ..config
    };
    let text = config.reference_path().unwrap_err().to_string();
    assert!(text.contains("map.path.json"), "{text}");
    // A map's path is looked for where `rtrl record --map` writes it.
    let config = LiveConfig {
        path: None,
        map: Some("no-such-map".into()),
        ..config
    };
    let text = config.reference_path().unwrap_err().to_string();
    assert!(
        text.contains("tracks/paths/no-such-map.path.json")
            && text.contains("rtrl record --map no-such-map"),
        "{text}"
    );
}

fn json_lines(stdout: &str) -> Vec<serde_json::Value> {
    stdout
        .lines()
        .map(|line| serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {line}")))
        .collect()
}

/// `[live]` for the `rtrl sim` window at `address` showing `track`.
fn live_toml(address: &str, track: &str) -> String {
    format!("[live]\ntelemetry = \"{address}\"\ntrack = \"{track}\"\ntelemetry_timeout = 5.0\n")
}

#[cfg(feature = "torch")]
#[test]
fn a_policy_trained_in_the_synthetic_env_finishes_the_oval_live_at_20_hz() {
    let Some(_display) = take_display() else {
        return;
    };
    let (dir, training, run) = oval_policy();

    // This build drives the saved policy through the same lap in the synthetic env, to the
    // step: the final evaluation of `rtrl train` is lap 0 of `rtrl run`.
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("summary.json")).unwrap()).unwrap();
    let replayed = rtrl_on_cpu(
        training,
        &["run", "--policy", run.to_str().unwrap(), "--json"],
    );
    assert!(replayed.status.success(), "{}", text(&replayed.stderr));
    let replayed = json_lines(&text(&replayed.stdout));
    assert_eq!(
        replayed[1]["mean_lap_time"], summary["mean_lap_time"],
        "rtrl run {} against rtrl train's final evaluation {summary}",
        replayed[1]
    );
    assert_eq!(replayed[1]["mean_return"], summary["mean_return"]);

    let (_sim, address) = start_sim(&["--track", "oval"]);
    focus_sim_window();
    let local = dir.path().join("live.toml");
    std::fs::write(&local, live_toml(&address, "oval")).unwrap();
    let driven = rtrl_on_cpu(
        &local,
        &[
            "run",
            "--live",
            "--profile",
            "sim",
            "--policy",
            run.to_str().unwrap(),
            "--json",
        ],
    );
    assert!(driven.status.success(), "{}", text(&driven.stderr));
    let printed = json_lines(&text(&driven.stdout));
    let (lap, summary) = (&printed[0], &printed[1]);
    eprintln!("lap {lap}\nsummary {summary}");
    assert_eq!(lap["finished"], true, "the lap is finished live: {lap}");
    let lap_time = lap["lap_time"].as_f64().unwrap();
    let limit = summary["limit_lap_time"].as_f64().unwrap();
    assert!(
        lap_time > limit && lap_time < 3.0 * limit,
        "lap {lap_time} s, limit {limit} s"
    );
    let timing = &summary["live_loop"];
    assert_eq!(timing["timeouts"], 0, "{timing}");
    let period = timing["mean_period_ms"].as_f64().unwrap();
    assert!((period - 50.0).abs() < 1.0, "20 Hz: {timing}");
    assert!(timing["steps"].as_u64().unwrap() as f64 > 0.9 * lap_time * 20.0);
    // Steps start on schedule: within half a step (a loaded machine measured 12 ms p99).
    assert!(timing["jitter_p99_ms"].as_f64().unwrap() < 25.0, "{timing}");
}

#[test]
fn check_live_show_draws_the_beams_the_speed_and_the_reward_in_its_window() {
    let Some(_display) = take_display() else {
        return;
    };
    // Small enough that the check window fits below the sim window on Xvfb's 1280×1024.
    let (_sim, address) = start_sim(&["--autopilot", "--size", "640x320"]);
    let sim = xdotool(&["search", "--sync", "--name", "^rtrl-sim$"]);
    xdotool(&[
        "windowmove",
        "--sync",
        sim.lines().next().unwrap(),
        "0",
        "0",
    ]);
    let dir = tempfile::tempdir().unwrap();
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tracks/paths/classic.path.json");
    let _check = Spawned::start(&[
        "check",
        "--live",
        "--show",
        "--telemetry",
        &address,
        "--path",
        path.to_str().unwrap(),
        "--out",
        dir.path().join("pictures").to_str().unwrap(),
        "--every",
        "1000000",
    ]);
    xdotool(&["search", "--sync", "--name", "^rtrl check$"]);
    std::thread::sleep(Duration::from_secs(2));
    let shot = dir.path().join("shot");
    let captured = rtrl(&[
        "capture",
        "--window",
        "rtrl check",
        "--out",
        shot.to_str().unwrap(),
        "--seconds",
        "0.5",
        "--fps",
        "4",
    ]);
    assert!(captured.status.success(), "{}", text(&captured.stderr));
    let picture = image::open(shot.join("000001.png")).unwrap().to_rgba8();
    assert_eq!(picture.dimensions(), (640, 320));
    let count = |rgba: [u8; 4]| picture.pixels().filter(|p| p.0 == rgba).count();
    // 19 blue beams, each ending in a red square; the yellow figures of speed and reward.
    assert!(
        count([40, 120, 255, 255]) > 2_000,
        "beams: {}",
        count([40, 120, 255, 255])
    );
    assert!(
        count([255, 40, 40, 255]) >= 19 * 20,
        "hits: {}",
        count([255, 40, 40, 255])
    );
    assert!(
        count([255, 255, 0, 255]) > 100,
        "figures: {}",
        count([255, 255, 0, 255])
    );
}

#[test]
fn run_watch_opens_a_sim_window_and_the_policy_finishes_a_lap_in_it() {
    let Some(_display) = take_display() else {
        return;
    };
    // The README's first command, with the policy shipped to be watched on the oval.
    let driven = rtrl(&[
        "run",
        "--watch",
        "--policy",
        shipped_oval_policy().to_str().unwrap(),
        "--json",
    ]);
    assert!(driven.status.success(), "{}", text(&driven.stderr));
    let printed = json_lines(&text(&driven.stdout));
    assert_eq!(printed[0]["finished"], true, "{printed:?}");
    assert_eq!(printed[1]["track"], "oval", "{}", printed[1]);
    assert!(printed[1]["live_loop"]["steps"].as_u64().unwrap() > 0);
    // The window it opened closed with it.
    let windows = Command::new("xdotool")
        .args(["search", "--name", "rtrl-sim"])
        .output()
        .unwrap();
    assert!(
        text(&windows.stdout).trim().is_empty(),
        "{}",
        text(&windows.stdout)
    );
}

#[test]
fn ctrl_c_during_a_live_lap_ends_it_and_lets_every_key_go() {
    let Some(_display) = take_display() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let (_sim, address) = start_sim(&["--track", "oval"]);
    focus_sim_window();
    let local = dir.path().join("live-ctrl-c.toml");
    std::fs::write(&local, live_toml(&address, "oval")).unwrap();
    let mut stream = telemetry_stream(&address);
    let mut driving = Running(
        Command::new(env!("CARGO_BIN_EXE_rtrl"))
            .args(["--config", local.to_str().unwrap(), "--device", "cpu"])
            .args(["run", "--live", "--profile", "sim", "--episodes", "5"])
            .args(["--policy", shipped_oval_policy().to_str().unwrap()])
            .env_remove("RTRL_CONFIG")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start rtrl run --live"),
    );
    // The policy drives the first lap with the accelerator held.
    let deadline = Instant::now() + Duration::from_secs(30);
    while newest_frame(&mut stream).gas != 1.0 {
        assert!(Instant::now() < deadline, "the policy never pressed gas");
    }
    let status = driving.interrupt();
    let mut stderr = String::new();
    let mut stdout = String::new();
    driving
        .0
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut stderr)
        .unwrap();
    driving
        .0
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut stdout)
        .unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let after = newest_frame(&mut stream);
    assert_eq!(
        (after.gas, after.brake, after.steer),
        (0.0, 0.0, 0.0),
        "after Ctrl-C: {after:?}; rtrl run: {status:?}, {stderr}"
    );
    assert!(status.success(), "{status:?}: {stderr}");
    assert!(stderr.contains("stopped during lap 1"), "{stderr}");
    assert!(stdout.is_empty(), "no lap was driven to its end: {stdout}");
}

/// DCAC, with the delays measured by the high-rate mode's capture at 20 Hz.
#[cfg(feature = "torch")]
const LIVE_TRAINING: &str = "seed = 2
[learner]
algorithm = \"dcac\"
hidden = [64, 64]
batch_size = 64
[real_time]
capture = \"continuous\"
[train]
steps = 500
start_steps = 200
checkpoint_every = 250
report_every = 100
[remote]
publish_every = 50
";

#[cfg(feature = "torch")]
#[test]
fn a_short_live_training_run_checkpoints_and_its_samples_are_valid() {
    let Some(_display) = take_display() else {
        return;
    };
    let (_sim, address) = start_sim(&[]);
    focus_sim_window();
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("live.toml");
    std::fs::write(
        &config,
        format!("{LIVE_TRAINING}{}", live_toml(&address, "classic")),
    )
    .unwrap();
    let run = dir.path().join("live-run");
    let out = rtrl_on_cpu(
        &config,
        &[
            "train",
            "--live",
            "--profile",
            "sim",
            "--out",
            run.to_str().unwrap(),
        ],
    );
    assert!(out.status.success(), "{}", text(&out.stderr));
    let stdout = text(&out.stdout);
    assert!(stdout.contains("rtrl train --live: DCAC"), "{stdout}");
    assert!(run.join("checkpoint/policy.safetensors").exists());
    assert!(run.join("policy.safetensors").exists());

    let live: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("live.json")).unwrap()).unwrap();
    let timing = &live["live_loop"];
    assert_eq!(timing["timeouts"], 0, "no time step timed out: {timing}");
    assert!((timing["mean_period_ms"].as_f64().unwrap() - 50.0).abs() < 1.0);
    assert!(live["worker"]["steps"].as_u64().unwrap() >= 500, "{live}");
    // Every step reported its measured ω, within the action buffer (2 actions: ω ≤ 1), most
    // of them a fresh observation.
    let omega: Vec<u64> = timing["omega_counts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n.as_u64().unwrap())
        .collect();
    assert!(
        omega.len() <= 2 && omega.iter().sum::<u64>() >= 500,
        "{timing}"
    );
    assert!(omega[0] > omega.iter().skip(1).sum::<u64>(), "{timing}");

    // Every episode the trainer learnt from earned progress rewards: path points / 100, and
    // 100 more for a finish; its length fits the steps driven.
    let episodes = std::fs::read_to_string(run.join("episodes.jsonl")).unwrap();
    let episodes = json_lines(&episodes);
    assert!(!episodes.is_empty());
    let mut steps = 0;
    for episode in &episodes {
        let finish = if episode["finished"] == true {
            100.0
        } else {
            0.0
        };
        let points = (episode["episode_return"].as_f64().unwrap() - finish) * 100.0;
        assert!(
            points > -1e-6 && (points - points.round()).abs() < 1e-6,
            "{episode}"
        );
        steps += episode["length"].as_u64().unwrap();
    }
    assert!(steps <= live["worker"]["steps"].as_u64().unwrap());

    // The dashboard follows the loop as it drives: period and timeouts at each episode's end.
    let scalars = common::tensorboard_scalars(
        &run,
        &[
            "loop/timeouts",
            "loop/start_jitter_p99_ms",
            "loop/observation_age_p50_ms",
            "loss/critic",
        ],
    );
    let periods = scalars["loop/mean_period_ms"].as_array().unwrap();
    assert_eq!(periods.len(), episodes.len(), "{scalars}");
    assert!(
        periods
            .iter()
            .all(|p| (p[1].as_f64().unwrap() - 50.0).abs() < 1.0),
        "{scalars}"
    );
}

#[test]
fn bench_live_times_the_loop_on_the_sim_window_in_step_and_continuous_capture() {
    let Some(_display) = take_display() else {
        return;
    };
    let out = rtrl(&[
        "--device", "cpu", "bench", "--live", "--steps", "300", "--json",
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let lines = json_lines(&text(&out.stdout));
    assert_eq!(lines.len(), 3, "{lines:?}");
    for (line, (hz, capture)) in
        lines
            .iter()
            .zip([(20.0, "step"), (50.0, "continuous"), (100.0, "continuous")])
    {
        eprintln!("{line}");
        assert_eq!(
            (
                line["hz"].as_f64().unwrap(),
                line["capture"].as_str().unwrap()
            ),
            (hz, capture)
        );
        assert_eq!(line["steps"], 300);
        let (period, nominal) = (line["mean_period_ms"].as_f64().unwrap(), 1000.0 / hz);
        assert!(period > 0.98 * nominal, "{line}");
        assert!(
            period < 1.02 * nominal || line["timeouts"].as_u64().unwrap() > 0,
            "{line}"
        );
        for figure in [
            "window_capture_ms",
            "observation_ms",
            "inference_ms",
            "send_control_ms",
        ] {
            assert!(line[figure].as_f64().unwrap() > 0.0, "{figure}: {line}");
        }
        let (p50, p99) = (
            line["observation_age_p50_ms"].as_f64().unwrap(),
            line["observation_age_p99_ms"].as_f64().unwrap(),
        );
        assert!(0.0 < p50 && p50 <= p99, "{line}");
        if capture == "continuous" {
            // The newest capture is fresh, not queued: it is at most its own observe time plus
            // one capture cycle (a step, or the observe time where capturing takes longer) old.
            // A loaded machine makes capturing slow, not the observation stale.
            let observe = line["observe_ms"].as_f64().unwrap();
            assert!(p50 < observe + 1.5 * nominal.max(observe), "{line}");
        }
    }
}

#[test]
fn keys_a_killed_process_left_held_are_let_go_by_release_every_key_anywhere() {
    let Some(_display) = take_display() else {
        return;
    };
    let (_sim, address) = start_sim(&["--track", "oval"]);
    focus_sim_window();
    let mut stream = telemetry_stream(&address);
    let mut holding = Running(
        Command::new(env!("CARGO_BIN_EXE_rtrl"))
            .args(["keys", "--action", "1,0,0", "--seconds", "60"])
            .env_remove("RTRL_CONFIG")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start rtrl keys"),
    );
    let deadline = Instant::now() + Duration::from_secs(30);
    while newest_frame(&mut stream).gas != 1.0 {
        assert!(Instant::now() < deadline, "rtrl keys never pressed gas");
    }
    // Killed as Windows ends a process whose console closed: no unwinding, no release. XTEST
    // keys outlive their client: the accelerator stays held.
    holding.0.kill().unwrap();
    holding.0.wait().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(newest_frame(&mut stream).gas, 1.0, "held after the kill");
    // What rtrl's console handler does before Windows ends the process.
    control::keyboard::release_every_key_anywhere().unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let after = newest_frame(&mut stream);
    assert_eq!(
        (after.gas, after.brake, after.steer),
        (0.0, 0.0, 0.0),
        "{after:?}"
    );
}
