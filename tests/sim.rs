//! `rtrl sim` as a process: telemetry over real loopback TCP, the window on a real X server.

use std::net::TcpStream;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::{
    Running, focus_sim_window, newest_frame, read_frame, start_sim, take_display, telemetry_stream,
    xdotool,
};

#[test]
fn headless_autopilot_serves_until_the_finish_then_keeps_the_finished_state() {
    let (_sim, address) = start_sim(&[
        "--headless",
        "--autopilot",
        "--track",
        "classic",
        "--time-scale",
        "10",
    ]);
    let mut stream = telemetry_stream(&address);
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut last = read_frame(&mut stream);
    let mut frames = 1;
    while !last.is_finished() {
        assert!(Instant::now() < deadline, "no finish within 30 s: {last:?}");
        let frame = read_frame(&mut stream);
        assert!(
            frame.distance >= last.distance,
            "distance went back: {last:?} → {frame:?}"
        );
        last = frame;
        frames += 1;
    }
    assert!(frames > 100, "only {frames} frames before the finish");
    assert!(last.distance > 1600.0, "finished after {} m", last.distance);
    for _ in 0..20 {
        let frame = read_frame(&mut stream);
        assert!(frame.is_finished());
        assert_eq!(
            (frame.x, frame.z, frame.distance),
            (last.x, last.z, last.distance)
        );
    }
}

fn rtrl(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rtrl"))
        .args(args)
        .output()
        .expect("run rtrl")
}

#[test]
fn info_prints_limit_and_autopilot_laps_of_every_built_in_track() {
    let out = rtrl(&["sim", "--info"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for name in ["classic", "oval", "technical", "long"] {
        let line = text
            .lines()
            .find(|line| line.starts_with(name))
            .unwrap_or_else(|| panic!("{name} missing from {text}"));
        let columns: Vec<&str> = line.split_whitespace().collect();
        let limit: f64 = columns[2].parse().unwrap();
        let autopilot: f64 = columns[3].parse().unwrap();
        assert!(limit > 10.0 && autopilot > limit, "{line}");
        assert_eq!(columns[4], "0", "wall contacts: {line}");
    }
}

#[test]
fn unknown_track_and_bad_size_are_clear_errors() {
    let out = rtrl(&["sim", "--info", "--track", "monza"]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr)
            .contains("unknown track `monza`; built-in tracks: classic")
    );
    let out = rtrl(&["sim", "--size", "958by488"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("is not WIDTHxHEIGHT"));
}

#[test]
fn window_titled_rtrl_sim_opens_on_the_x_display() {
    let Some(_display) = take_display() else {
        return;
    };
    let (_sim, address) = start_sim(&["--autopilot", "--track", "oval", "--size", "256x128"]);
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let tree = Command::new("xwininfo")
            .args(["-root", "-tree"])
            .output()
            .expect("xwininfo (apt package x11-utils)");
        let tree = String::from_utf8_lossy(&tree.stdout);
        if let Some(line) = tree.lines().find(|line| line.contains("\"rtrl-sim\"")) {
            assert!(line.contains("256x128"), "{line}");
            break;
        }
        assert!(Instant::now() < deadline, "no rtrl-sim window:\n{tree}");
        std::thread::sleep(Duration::from_millis(100));
    }
    let mut stream = telemetry_stream(&address);
    let first = read_frame(&mut stream);
    std::thread::sleep(Duration::from_millis(500));
    let mut later = read_frame(&mut stream);
    for _ in 0..10 {
        later = read_frame(&mut stream);
    }
    assert!(
        later.x > first.x,
        "the autopilot drives in the window: {first:?} → {later:?}"
    );
}

#[test]
fn window_reads_the_arrow_keys_and_a_backspace_tap_within_one_frame_respawns() {
    let Some(_display) = take_display() else {
        return;
    };
    // 5 frames a second: a frame as slow as the window's under a loaded Wine.
    let (_sim, address) = start_sim(&["--track", "oval", "--size", "256x128", "--fps", "5"]);
    focus_sim_window();
    let mut stream = telemetry_stream(&address);
    assert_eq!(
        newest_frame(&mut stream).speed,
        0.0,
        "stands still without keys"
    );
    xdotool(&["keydown", "Up"]);
    std::thread::sleep(Duration::from_millis(1000));
    let driving = newest_frame(&mut stream);
    xdotool(&["keyup", "Up"]);
    assert!(
        driving.speed > 15.0 && driving.gas == 1.0,
        "Up is the gas: {driving:?}"
    );
    // Pressed and released within one frame (a few ms): the game still sees the press.
    xdotool(&["keydown", "BackSpace"]);
    xdotool(&["keyup", "BackSpace"]);
    std::thread::sleep(Duration::from_millis(500));
    let respawned = newest_frame(&mut stream);
    assert_eq!(
        (respawned.speed, respawned.distance),
        (0.0, 0.0),
        "{respawned:?}"
    );
}

#[test]
fn captured_sim_window_gives_the_renderers_lidar_for_the_same_car_state() {
    let Some(_display) = take_display() else {
        return;
    };
    use capture::{CaptureMethod, Lidar, LidarConfig, WindowCapture};
    use tracks::render::Renderer;
    // No autopilot and no keys: the car stands on the start line.
    let (_sim, _address) = start_sim(&["--track", "oval", "--no-hud"]);
    let track = std::sync::Arc::new(tracks::find("oval").unwrap());
    let world = tracks::World::new(track.clone(), tracks::CarParams::default());
    let renderer = Renderer::standard(&track, 958, 488);
    let mut rendered = vec![0; 4 * 958 * 488];
    renderer.render(world.pose(), &mut rendered);
    let lidar = Lidar::new(LidarConfig::default(), 958, 488).unwrap();
    let mut expected = [0.0; 19];
    lidar.scan_rgba(&rendered, 958, 488, &mut expected).unwrap();

    let deadline = Instant::now() + Duration::from_secs(10);
    for method in [CaptureMethod::Shm, CaptureMethod::Xcap] {
        let mut window = loop {
            match WindowCapture::open("rtrl-sim", Some((958, 488)), method) {
                Ok(window) => break window,
                Err(e) if Instant::now() < deadline => {
                    eprintln!("waiting for the window: {e}");
                    std::thread::sleep(Duration::from_millis(200));
                }
                Err(e) => panic!("{e}"),
            }
        };
        // A frame or two after mapping can still be blank; the sim draws every 10 ms.
        std::thread::sleep(Duration::from_millis(300));
        let frame = window.capture().unwrap();
        let mut seen = [0.0; 19];
        lidar.scan_rgba(frame.rgba(), 958, 488, &mut seen).unwrap();
        assert_eq!(seen, expected, "{method:?}");
        assert_eq!(
            frame.rgba(),
            &rendered[..],
            "{method:?}: the window shows the rendered frame"
        );
    }
}

#[test]
fn missing_window_lists_the_open_ones() {
    let Some(_display) = take_display() else {
        return;
    };
    let err = capture::WindowCapture::open("Trackmania", None, capture::CaptureMethod::Auto)
        .err()
        .expect("no TrackMania here")
        .to_string();
    assert!(
        err.starts_with("no window titled `Trackmania`; open windows:"),
        "{err}"
    );
}

#[test]
fn capture_records_the_live_sim_window_into_a_sequence() {
    let Some(_display) = take_display() else {
        return;
    };
    let (_sim, _address) = start_sim(&["--autopilot", "--track", "oval"]);
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().join("live");
    let deadline = Instant::now() + Duration::from_secs(10);
    let out = loop {
        let out = rtrl(&[
            "capture",
            "--window",
            "rtrl-sim",
            "--out",
            out_dir.to_str().unwrap(),
            "--seconds",
            "1",
            "--fps",
            "10",
        ]);
        if out.status.success() || Instant::now() > deadline {
            break out;
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let sequence = capture::Sequence::open(&out_dir).unwrap();
    assert!(
        (8..=11).contains(&sequence.len()),
        "{} frames",
        sequence.len()
    );
    assert_eq!((sequence.meta().width, sequence.meta().height), (958, 488));
    let times: Vec<f64> = sequence.records().iter().map(|r| r.time).collect();
    assert!(times.windows(2).all(|w| w[1] > w[0]), "{times:?}");
    let first = sequence.frame(0).unwrap();
    let last = sequence.frame(sequence.len() - 1).unwrap();
    assert!(
        first.rgba() != last.rgba(),
        "the car moved between the first and last frame"
    );
}

#[test]
fn check_live_prints_lidar_speed_and_timings_of_the_sim_window() {
    let Some(_display) = take_display() else {
        return;
    };
    let (_sim, address) = start_sim(&["--autopilot", "--track", "oval"]);
    let dir = tempfile::tempdir().unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    let out = loop {
        let out = rtrl(&[
            "check",
            "--live",
            "--window",
            "rtrl-sim",
            "--telemetry",
            &address,
            "--frames",
            "30",
            "--every",
            "10",
            "--json",
            "--out",
            dir.path().to_str().unwrap(),
        ]);
        if out.status.success() || Instant::now() > deadline {
            break out;
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let frames: Vec<serde_json::Value> = text
        .lines()
        .filter(|line| line.starts_with('{'))
        .map(|line| serde_json::from_str(line).unwrap())
        .collect();
    assert_eq!(frames.len(), 30);
    let last = &frames[29];
    assert_eq!(last["lidar"].as_array().unwrap().len(), 19);
    assert_eq!(last["observation"].as_array().unwrap().len(), 1 + 4 * 19);
    assert!(
        last["speed"].as_f64().unwrap() > 0.0,
        "the autopilot drives: {last}"
    );
    assert!(last["capture_us"].as_f64().unwrap() > 0.0);
    let pictures = std::fs::read_dir(dir.path()).unwrap().count();
    assert_eq!(pictures, 3, "a picture every 10 frames");
}

#[test]
fn window_of_the_wrong_size_is_refused_with_both_sizes() {
    let Some(_display) = take_display() else {
        return;
    };
    let (_sim, _address) = start_sim(&["--track", "oval", "--size", "256x128"]);
    let deadline = Instant::now() + Duration::from_secs(10);
    let err = loop {
        match capture::WindowCapture::open(
            "rtrl-sim",
            Some((958, 488)),
            capture::CaptureMethod::Auto,
        ) {
            Err(capture::WindowError::NotFound { .. }) if Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(100));
            }
            Err(e) => break e.to_string(),
            Ok(_) => panic!("a 256×128 window passed for 958×488"),
        }
    };
    assert!(
        err.contains("is 256×128, the pipeline expects 958×488"),
        "{err}"
    );
}

#[test]
fn record_writes_the_resampled_lap_from_a_telemetry_feed() {
    let (_sim, address) = start_sim(&[
        "--headless",
        "--autopilot",
        "--track",
        "oval",
        "--time-scale",
        "10",
    ]);
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("oval.path.json");
    let out = rtrl(&[
        "record",
        "--telemetry",
        &address,
        "--out",
        file.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let path = reward::ReferencePath::load(&file).unwrap();
    let race = tracks::find("oval").unwrap().race_length;
    assert!(
        (path.length - race).abs() < 0.03 * race,
        "{} m recorded, race {race} m",
        path.length
    );
    assert_eq!(path.spacing, 0.1);
    assert_eq!(path.points.len(), (path.length / 0.1) as usize + 1);
}

#[test]
fn record_from_a_silent_feed_says_so_and_writes_nothing() {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let address = listener.local_addr().unwrap().to_string();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("never.path.json");
    let out = rtrl(&[
        "record",
        "--telemetry",
        &address,
        "--out",
        file.to_str().unwrap(),
        "--silence",
        "0.5",
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("is the plugin loaded and the game on a map?"),
        "{stderr}"
    );
    assert!(!file.exists());
}

/// A feed that drives 0 → 2 m along x to the finish, with one frame between whose `bad`
/// value no car sends.
fn feed_with_one_bad_frame(bad: reward::Telemetry) -> String {
    use std::io::Write;
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let address = listener.local_addr().unwrap().to_string();
    std::thread::spawn(move || {
        let Ok((mut stream, _)) = listener.accept() else {
            return;
        };
        let at = |x: f32, finished: f32| reward::Telemetry {
            x,
            distance: x,
            speed: 20.0,
            finished,
            ..reward::Telemetry::default()
        };
        let frames = (0..=10)
            .map(|k| at(k as f32 * 0.1, 0.0))
            .chain([bad])
            .chain((11..=20).map(|k| at(k as f32 * 0.1, 0.0)))
            .chain([at(2.0, 1.0); 20]);
        for frame in frames {
            if stream.write_all(&frame.to_plain_bytes()).is_err() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        std::thread::sleep(Duration::from_secs(30));
    });
    address
}

#[test]
fn record_refuses_an_infinite_a_far_away_and_a_nan_position_and_writes_the_lap() {
    for bad in [
        reward::Telemetry {
            x: f32::INFINITY,
            ..reward::Telemetry::default()
        },
        reward::Telemetry {
            z: 1e30,
            ..reward::Telemetry::default()
        },
        reward::Telemetry {
            y: f32::NAN,
            ..reward::Telemetry::default()
        },
    ] {
        let address = feed_with_one_bad_frame(bad);
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("lap.path.json");
        let mut recording = Running(
            Command::new(env!("CARGO_BIN_EXE_rtrl"))
                .args(["record", "--telemetry", &address, "--out"])
                .arg(&file)
                .env_remove("RTRL_CONFIG")
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap(),
        );
        let deadline = Instant::now() + Duration::from_secs(20);
        let status = loop {
            if let Some(status) = recording.0.try_wait().unwrap() {
                break status;
            }
            assert!(
                Instant::now() < deadline,
                "{bad:?}: still recording after 20 s"
            );
            std::thread::sleep(Duration::from_millis(50));
        };
        let mut stderr = String::new();
        std::io::Read::read_to_string(&mut recording.0.stderr.take().unwrap(), &mut stderr)
            .unwrap();
        assert!(status.success(), "{bad:?}: {stderr}");
        assert!(stderr.contains("refused a telemetry frame"), "{stderr}");
        let path = reward::ReferencePath::load(&file).unwrap();
        assert!(
            (path.length - 2.0).abs() < 0.01,
            "{bad:?}: the lap 0 → 2 m: {} m",
            path.length
        );
    }
}

#[test]
fn keyboard_controller_drives_the_sim_and_releases_every_key_on_drop_and_panic() {
    use control::{Action, Controller, KeyboardConfig, KeyboardController};
    let Some(_display) = take_display() else {
        return;
    };
    let (_sim, address) = start_sim(&["--track", "oval", "--size", "256x128"]);
    focus_sim_window();
    let mut stream = telemetry_stream(&address);
    let mut keyboard = KeyboardController::new(&KeyboardConfig::default()).unwrap();
    keyboard.apply(Action::new(1.0, 0.0, 0.0)).unwrap();
    std::thread::sleep(Duration::from_millis(1000));
    let fast = newest_frame(&mut stream);
    assert!(fast.speed > 20.0 && fast.gas == 1.0, "gas: {fast:?}");
    keyboard.apply(Action::new(1.0, 0.0, 1.0)).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let turning = newest_frame(&mut stream);
    assert_eq!(turning.steer, 1.0, "right: {turning:?}");
    assert!(
        turning.z < fast.z,
        "turning right on the first straight (along +x) goes to -z: {turning:?}"
    );
    keyboard.apply(Action::new(0.0, 1.0, 0.0)).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let braking = newest_frame(&mut stream);
    assert!(
        braking.brake == 1.0 && braking.speed < turning.speed,
        "brake: {braking:?}"
    );
    drop(keyboard);
    std::thread::sleep(Duration::from_millis(200));
    let released = newest_frame(&mut stream);
    assert_eq!(
        (released.gas, released.brake, released.steer),
        (0.0, 0.0, 0.0),
        "after drop: {released:?}"
    );

    // A panic with keys held: unwinding drops the controller, which lets go.
    let panicked = std::thread::spawn(|| {
        let mut keyboard = KeyboardController::new(&KeyboardConfig::default()).unwrap();
        keyboard.apply(Action::new(1.0, 0.0, -1.0)).unwrap();
        std::thread::sleep(Duration::from_millis(300));
        panic!("a bug with the accelerator held");
    })
    .join();
    assert!(panicked.is_err());
    std::thread::sleep(Duration::from_millis(200));
    let after_panic = newest_frame(&mut stream);
    assert_eq!(
        (after_panic.gas, after_panic.steer),
        (0.0, 0.0),
        "after a panic: {after_panic:?}"
    );
}

/// The focused oval window (256×128), its telemetry, and `rtrl keys` holding gas and left,
/// once the window shows them held.
fn oval_window_with_rtrl_keys_holding_gas_and_left() -> (Running, TcpStream, Running) {
    let (sim, address) = start_sim(&["--track", "oval", "--size", "256x128"]);
    focus_sim_window();
    let mut stream = telemetry_stream(&address);
    let keys = Command::new(env!("CARGO_BIN_EXE_rtrl"))
        .args(["keys", "--action", "1,0,-1", "--seconds", "30"])
        .stdout(Stdio::null())
        .spawn()
        .expect("start rtrl keys");
    let keys = Running(keys);
    let deadline = Instant::now() + Duration::from_secs(10);
    while newest_frame(&mut stream).gas != 1.0 {
        assert!(
            Instant::now() < deadline,
            "the keys never reached the window"
        );
    }
    (sim, stream, keys)
}

#[test]
fn ctrl_c_on_rtrl_keys_lets_every_key_go() {
    let Some(_display) = take_display() else {
        return;
    };
    let (_sim, mut stream, mut keys) = oval_window_with_rtrl_keys_holding_gas_and_left();
    let status = keys.interrupt();
    assert!(status.success(), "{status:?}");
    std::thread::sleep(Duration::from_millis(200));
    let after = newest_frame(&mut stream);
    assert_eq!(
        (after.gas, after.steer),
        (0.0, 0.0),
        "after Ctrl-C: {after:?}"
    );
}

#[test]
fn a_key_a_killed_process_left_held_is_let_go_by_the_next_controller() {
    use control::{KeyboardConfig, KeyboardController};
    let Some(_display) = take_display() else {
        return;
    };
    let (_sim, mut stream, mut keys) = oval_window_with_rtrl_keys_holding_gas_and_left();
    // SIGKILL: nothing of rtrl runs, and the X server keeps its XTEST keys held.
    keys.0.kill().unwrap();
    keys.0.wait().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let stuck = newest_frame(&mut stream);
    assert_eq!(
        (stuck.gas, stuck.steer),
        (1.0, -1.0),
        "still held: {stuck:?}"
    );

    let _keyboard = KeyboardController::new(&KeyboardConfig::default()).unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let released = newest_frame(&mut stream);
    assert_eq!(
        (released.gas, released.steer),
        (0.0, 0.0),
        "a new controller starts with its keys up: {released:?}"
    );
}
