//! The `rtrl` binary as a user runs it: real process, real files.

mod common;

use std::process::Command;

use common::{rtrl, text};

#[cfg(feature = "torch")]
#[test]
fn doctor_proves_libtorch_learns() {
    let out = rtrl(&["doctor", "--json", "--device", "cpu", "--seed", "3"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    let initial = report["initial_loss"].as_f64().unwrap();
    let final_loss = report["final_loss"].as_f64().unwrap();
    assert_eq!(report["device"], "Cpu");
    assert!(final_loss * 10.0 < initial, "{report}");
}

#[test]
fn config_file_and_flags_combine() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("rtrl.toml");
    std::fs::write(&path, "seed = 9\ndevice = \"cuda:1\"\n").unwrap();
    let out = rtrl(&[
        "--config",
        path.to_str().unwrap(),
        "--device",
        "cpu",
        "config",
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let printed = text(&out.stdout);
    assert!(
        printed.starts_with("seed = 9\ndevice = \"cpu\"\n"),
        "{printed}"
    );
    assert!(printed.contains("[lidar]\nbeams = 19\n"), "{printed}");
}

#[test]
fn bad_config_key_fails_with_file_key_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("typo.toml");
    std::fs::write(&path, "seed = 1\ndevise = \"cpu\"\n").unwrap();
    let out = rtrl(&["--config", path.to_str().unwrap(), "config"]);
    assert!(!out.status.success());
    let stderr = text(&out.stderr);
    assert!(stderr.contains("typo.toml"), "{stderr}");
    assert!(stderr.contains("unknown field `devise`"), "{stderr}");
    assert!(stderr.contains("line 2"), "{stderr}");
}

#[test]
fn missing_config_file_is_named() {
    let out = rtrl(&["--config", "/nonexistent/rtrl.toml", "config"]);
    assert!(!out.status.success());
    assert!(text(&out.stderr).contains("cannot read config file /nonexistent/rtrl.toml"));
}

fn data(path: &str) -> String {
    format!("{}/tests/data/{path}", env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn check_frame_prints_the_lidar_as_json_and_draws_it() {
    let dir = tempfile::tempdir().unwrap();
    let picture = dir.path().join("lidar.png");
    let out = rtrl(&[
        "check",
        "--frame",
        &data("sim-classic/000003.png"),
        "--json",
        "--out",
        picture.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let lidar = report["lidar"].as_array().unwrap();
    assert_eq!(lidar.len(), 19);
    // The observation the policy reads: speed, then 4 scans in frame heights (the first
    // frame fills the history), newest last.
    let observation = report["observation"].as_array().unwrap();
    assert_eq!(observation.len(), 1 + 4 * 19, "{report}");
    for (beam, pixels) in lidar.iter().enumerate() {
        let in_heights = observation[1 + 3 * 19 + beam].as_f64().unwrap();
        assert!((in_heights * 488.0 - pixels.as_f64().unwrap()).abs() < 1e-3);
    }
    assert!(
        lidar
            .iter()
            .all(|d| (20.0..=500.0).contains(&d.as_f64().unwrap())),
        "{report}"
    );
    assert_eq!(
        (report["width"].as_u64(), report["height"].as_u64()),
        (Some(958), Some(488))
    );
    assert!(std::fs::metadata(&picture).unwrap().len() > 10_000);
}

#[test]
fn check_frame_with_a_bad_png_names_it() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.png");
    std::fs::write(&bad, b"nope").unwrap();
    let out = rtrl(&["check", "--frame", bad.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("bad.png"),
        "{}",
        text(&out.stderr)
    );
}

#[test]
fn replay_reports_every_frame_and_the_stage_timings() {
    let out = rtrl(&["replay", &data("sim-classic"), "--json"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let lines: Vec<serde_json::Value> = text(&out.stdout)
        .lines()
        .map(|line| serde_json::from_str(line).unwrap())
        .collect();
    assert_eq!(lines.len(), 7, "6 frames and a summary");
    assert_eq!(lines[5]["index"], 5);
    assert_eq!(
        lines[5]["observation"].as_array().unwrap().len(),
        1 + 4 * 19
    );
    assert!(lines[6]["median_observe_us"].as_f64().unwrap() > 0.0);
    // The image pipeline's observation: speed, gear, rpm beside a stack of 4 frames.
    let out = rtrl(&[
        "replay",
        &data("sim-classic"),
        "--json",
        "--pipeline",
        "images",
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let last: serde_json::Value =
        serde_json::from_str(text(&out.stdout).lines().nth(5).unwrap()).unwrap();
    assert_eq!(last["observation"].as_array().unwrap().len(), 3);
    assert_eq!(last["stack_means"].as_array().unwrap().len(), 4);
    let out = rtrl(&["replay", "/nonexistent"]);
    assert!(text(&out.stderr).contains("/nonexistent is not a recorded sequence"));
}

#[test]
fn live_capture_on_wayland_or_without_x_says_why() {
    let out = Command::new(env!("CARGO_BIN_EXE_rtrl"))
        .args(["check", "--live", "--frames", "1"])
        .env("WAYLAND_DISPLAY", "wayland-0")
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("Wayland session"),
        "{}",
        text(&out.stderr)
    );
    let out = Command::new(env!("CARGO_BIN_EXE_rtrl"))
        .args(["capture", "--out", "/tmp/never-written", "--seconds", "1"])
        .env_remove("WAYLAND_DISPLAY")
        .env_remove("XDG_SESSION_TYPE")
        .env_remove("DISPLAY")
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("no X display"),
        "{}",
        text(&out.stderr)
    );
    assert!(!std::path::Path::new("/tmp/never-written").exists());
}

#[test]
fn the_documented_config_is_the_default_config() {
    let page =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/config.md")).unwrap();
    let section = &page[page.find("# Config").expect("a Config page")..];
    let start = section.find("```toml\n").expect("a toml block") + "```toml\n".len();
    let block = &section[start..start + section[start..].find("```").unwrap()];
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("documented.toml");
    std::fs::write(&path, block).unwrap();
    let documented = rtrl(&["--config", path.to_str().unwrap(), "config"]);
    assert!(documented.status.success(), "{}", text(&documented.stderr));
    let defaults = rtrl(&["config"]);
    assert_eq!(text(&documented.stdout), text(&defaults.stdout));
}

#[test]
fn bench_loop_prints_the_achieved_period_and_jitter_as_json() {
    let out = rtrl(&[
        "bench", "--loop", "--hz", "100,200", "--steps", "100", "--json",
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let lines: Vec<serde_json::Value> = text(&out.stdout)
        .lines()
        .map(|line| serde_json::from_str(line).expect("one JSON object a line"))
        .collect();
    assert_eq!(lines.len(), 2);
    for (line, hz) in lines.iter().zip([100.0, 200.0]) {
        assert_eq!(line["hz"], hz);
        assert_eq!(line["steps"], 100);
        // Elastic steps never run early; a step the shared machine made late
        // is reported as a timeout rather than hidden in the mean.
        let (period, nominal) = (line["mean_period_ms"].as_f64().unwrap(), 1000.0 / hz);
        assert!(period > 0.98 * nominal, "{line}");
        let late = period > 1.02 * nominal;
        assert!(!late || line["timeouts"].as_u64().unwrap() > 0, "{line}");
        let (p50, p99) = (
            line["jitter_p50_ms"].as_f64().unwrap(),
            line["jitter_p99_ms"].as_f64().unwrap(),
        );
        assert!(p50 <= p99, "{line}");
    }
}

#[test]
fn bench_remote_prints_samples_per_second_and_broadcast_latency_for_lidar_and_images() {
    let out = rtrl(&["bench", "--remote", "--json"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let lines: Vec<serde_json::Value> = text(&out.stdout)
        .lines()
        .map(|line| serde_json::from_str(line).expect("one JSON object a line"))
        .collect();
    assert_eq!(lines.len(), 2);
    for (line, pipeline) in lines.iter().zip(["lidar", "images"]) {
        assert_eq!(line["remote"], pipeline);
        assert!(line["samples_per_second"].as_f64().unwrap() > 0.0, "{line}");
        let (p50, max) = (
            line["broadcast_ms_p50"].as_f64().unwrap(),
            line["broadcast_ms_max"].as_f64().unwrap(),
        );
        assert!(0.0 < p50 && p50 <= max, "{line}");
        assert!(line["weights_bytes"].as_u64().unwrap() > 100_000, "{line}");
    }
    // Only each step's new frame travels: far less than its 4 × 64 × 64 stack.
    assert!(lines[1]["bytes_per_step"].as_f64().unwrap() < 16_384.0 / 2.0);
}

#[test]
fn record_from_the_feed_needs_a_map_or_a_file_and_live_needs_a_known_profile() {
    let out = rtrl(&["record", "--telemetry", "127.0.0.1:1"]);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("--map NAME"),
        "{}",
        text(&out.stderr)
    );
    let out = rtrl(&["run", "--policy", "p", "--live", "--profile", "gta"]);
    assert!(!out.status.success());
    let stderr = text(&out.stderr);
    assert!(
        stderr.contains("sim") && stderr.contains("trackmania"),
        "{stderr}"
    );
}

#[test]
fn bench_without_a_subject_says_what_it_can_time() {
    let out = rtrl(&["bench"]);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("--loop"),
        "{}",
        text(&out.stderr)
    );
}

#[cfg(not(feature = "torch"))]
#[test]
fn the_libtorch_free_build_says_what_to_use_for_the_commands_that_learn() {
    for command in [
        vec!["train"],
        vec!["trainer", "--steps", "10"],
        vec!["doctor"],
        vec!["bench", "--learn"],
    ] {
        let out = rtrl(&command);
        assert!(!out.status.success(), "{command:?} must fail");
        let stderr = text(&out.stderr);
        assert!(
            stderr.contains("built without libtorch") && stderr.contains("./x build"),
            "{command:?}: {stderr}"
        );
    }
}

#[test]
fn replay_with_a_path_earns_the_rewards_the_recorded_drive_earned() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("oval.path.json");
    let frames = dir.path().join("drive");
    let recorded = rtrl(&[
        "record",
        "--sim",
        "--track",
        "oval",
        "--out",
        path.to_str().unwrap(),
    ]);
    assert!(recorded.status.success(), "{}", text(&recorded.stderr));
    let driven = rtrl(&[
        "record",
        "--sim",
        "--track",
        "oval",
        "--frames",
        frames.to_str().unwrap(),
    ]);
    assert!(driven.status.success(), "{}", text(&driven.stderr));
    // "… the autopilot's N steps on oval (finished, return R); …"
    let said = text(&driven.stdout);
    let drive_return: f64 = said
        .split("return ")
        .nth(1)
        .and_then(|rest| rest.split(')').next())
        .and_then(|number| number.parse().ok())
        .unwrap_or_else(|| panic!("a return in {said:?}"));

    let out = rtrl(&[
        "replay",
        frames.to_str().unwrap(),
        "--path",
        path.to_str().unwrap(),
        "--json",
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let lines: Vec<serde_json::Value> = text(&out.stdout)
        .lines()
        .map(|line| serde_json::from_str(line).unwrap())
        .collect();
    let summary = lines.last().unwrap();
    let replayed = summary["return"].as_f64().unwrap();
    assert!(
        (replayed - drive_return).abs() < 0.05,
        "replayed {replayed}, driven {drive_return}: {summary}"
    );
    assert!(lines[1]["reward"].as_f64().is_some(), "{}", lines[1]);
    // Without the frames' telemetry a path cannot be followed.
    let out = rtrl(&[
        "replay",
        &data("sim-classic"),
        "--path",
        path.to_str().unwrap(),
    ]);
    assert!(
        text(&out.stderr).contains("needs the frames' telemetry"),
        "{}",
        text(&out.stderr)
    );
}

#[test]
fn a_worker_without_credentials_says_where_they_come_from() {
    let out = Command::new(env!("CARGO_BIN_EXE_rtrl"))
        .args(["worker", "--insecure", "--server", "127.0.0.1:1"])
        .env_remove("RTRL_CONFIG")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = text(&out.stderr);
    assert!(
        stderr.contains("no credentials: set [remote] credentials (or --credentials)")
            && stderr.contains("rtrl serve --gen-cert DIR"),
        "{stderr}"
    );
}

#[test]
fn keys_for_an_infinite_or_nan_time_is_a_clear_error_not_a_panic() {
    for seconds in ["inf", "NaN", "-1", "1e12"] {
        let out = rtrl(&["keys", &format!("--seconds={seconds}")]);
        assert_eq!(out.status.code(), Some(2), "{seconds}");
        let stderr = text(&out.stderr);
        assert!(
            stderr.contains("--seconds") && stderr.contains("from 0 to 3600"),
            "{seconds}: {stderr}"
        );
        assert!(!stderr.contains("panicked"), "{stderr}");
    }
}

#[test]
fn a_sim_of_width_zero_or_a_track_of_a_trillion_metres_is_a_config_error_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let track = dir.path().join("huge.toml");
    std::fs::write(
        &track,
        "name = \"huge\"\nsegments = [{ straight = 1e12 }]\n",
    )
    .unwrap();
    let cases = [
        ("[sim]\nwidth = 0\n", "width 0"),
        (
            &format!("[sim]\ntrack = {:?}\n", track.display().to_string()),
            "straight of 1000000000000 m",
        ),
    ];
    for (config, expected) in cases {
        let path = dir.path().join("rtrl.toml");
        std::fs::write(&path, config).unwrap();
        let out = rtrl(&[
            "--config",
            path.to_str().unwrap(),
            "bench",
            "--env",
            "--steps",
            "2",
        ]);
        let stderr = text(&out.stderr);
        assert!(!out.status.success(), "{config}");
        assert!(stderr.contains(expected), "{config}: {stderr}");
        assert!(!stderr.contains("panicked"), "{stderr}");
    }
}

#[cfg(feature = "torch")]
#[test]
fn a_policy_whose_stored_config_makes_other_observations_is_refused_naming_both_sizes() {
    let dir = tempfile::tempdir().unwrap();
    let shipped = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/policies/oval-keys.safetensors"
    );
    let file = learn::checkpoint::TensorFile::read(std::path::Path::new(shipped)).unwrap();
    let config = file.metadata(learn::run_folder::CONFIG_KEY).unwrap();
    assert!(config.contains("beams = 19"), "{config}");
    let mut metadata: std::collections::BTreeMap<String, String> =
        file.metadata.clone().into_iter().collect();
    metadata.insert(
        learn::run_folder::CONFIG_KEY.into(),
        config.replace("beams = 19", "beams = 9"),
    );
    let tensors: Vec<(String, tch::Tensor)> = file
        .tensors
        .iter()
        .map(|(name, tensor)| (name.clone(), tensor.shallow_clone()))
        .collect();
    let edited = dir.path().join("edited.safetensors");
    learn::checkpoint::write(&edited, &tensors, metadata).unwrap();
    let out = rtrl(&[
        "run",
        "--policy",
        edited.to_str().unwrap(),
        "--episodes",
        "1",
    ]);
    assert!(!out.status.success());
    let stderr = text(&out.stderr);
    assert!(
        stderr.contains("the policy reads 83 observation floats")
            && stderr.contains("this env gives 43 floats"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
}

#[cfg(unix)]
#[test]
fn serve_refuses_a_key_or_users_file_that_others_may_read_and_says_how_to_fix_it() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let creds = dir.path().join("creds");
    let made = rtrl(&["serve", "--gen-cert", creds.to_str().unwrap()]);
    assert!(made.status.success(), "{}", text(&made.stderr));
    for file in ["server.key", "users"] {
        let path = creds.join(file);
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
        let out = rtrl(&[
            "serve",
            "--cert",
            creds.join("server.crt").to_str().unwrap(),
            "--key",
            creds.join("server.key").to_str().unwrap(),
            "--users",
            creds.join("users").to_str().unwrap(),
            "--store",
            dir.path().join("store").to_str().unwrap(),
        ]);
        assert!(!out.status.success(), "{file}");
        let stderr = text(&out.stderr);
        assert!(
            stderr.contains(&format!("chmod 600 {}", path.display())),
            "{file}: {stderr}"
        );
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
    }
}
