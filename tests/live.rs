//! The live racing env on the real `rtrl sim` window: window capture, key presses and
//! telemetry over loopback, in the real-time loop at 20 Hz; and its startup checks.

use std::net::TcpListener;

use agent::env::sim::RacingSettings;
use agent::env::{
    Env, EnvError, LiveConfig, LiveProfile, LiveRacing, Pipeline, RealTimeEnv, follow_the_gap,
};
use control::KeyboardConfig;

mod common;
use common::{focus_sim_window, start_sim, take_display};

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
    let path = config.demonstration().unwrap();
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

#[test]
fn trackmania_needs_a_demonstration_path_and_a_corrupt_one_is_named() {
    let config = LiveConfig {
        profile: LiveProfile::Trackmania,
        ..LiveConfig::default()
    };
    let text = config.demonstration().unwrap_err().to_string();
    assert!(
        text.contains("no demonstration path") && text.contains("rtrl record"),
        "{text}"
    );
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("map.path.json");
    std::fs::write(&file, "{ not json").unwrap();
    let config = LiveConfig {
        path: Some(file),
        ..config
    };
    let text = config.demonstration().unwrap_err().to_string();
    assert!(text.contains("map.path.json"), "{text}");
}
