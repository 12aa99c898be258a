//! The Windows program, `rtrl.exe` (the libtorch-free build for `x86_64-pc-windows-gnu`), run
//! under Wine on the X display: its telemetry server read by the Linux client, the policy shipped
//! in `policies/` driven in the synthetic env to the Linux build's lap time, the live stack on
//! Windows code paths (GDI capture, scan-code keys, telemetry), a Windows worker feeding a Linux
//! trainer through a TLS NATS server, the writers, and the errors a user meets first.
//!
//! `./x test` builds the exe (`./x build-windows`), puts the `bcryptprimitives.dll` that Wine 8
//! lacks beside it, and runs these with `RTRL_WINDOWS_EXE` and `RTRL_WINE` set; a plain
//! `cargo test` leaves them out (they are ignored), since they need Wine and MinGW.

#![cfg(feature = "torch")] // the Windows worker's trainer is this build

mod common;

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use common::{
    Spawned, focus_sim_window, free_port, rtrl, shipped_oval_config, shipped_oval_policy,
    start_server, start_sim_command, take_display, text,
};
use reward::TelemetryClient;

const NEEDS_WINE: &str = "needs Wine and the Windows build: ./x test runs it";

/// `rtrl.exe ARGS` under Wine.
fn windows_rtrl(args: &[&str]) -> Command {
    let wine = std::env::var_os("RTRL_WINE")
        .unwrap_or_else(|| panic!("RTRL_WINE is not set: {NEEDS_WINE}"));
    let exe = std::env::var_os("RTRL_WINDOWS_EXE")
        .unwrap_or_else(|| panic!("RTRL_WINDOWS_EXE is not set: {NEEDS_WINE}"));
    let mut command = Command::new(wine);
    command.arg(exe).args(args).env_remove("RTRL_CONFIG");
    command
}

/// Runs `rtrl.exe ARGS` to its end.
fn windows_output(args: &[&str]) -> Output {
    windows_rtrl(args)
        .stdin(Stdio::null())
        .output()
        .expect("run rtrl.exe under Wine")
}

/// A Linux path as the Windows program names it (Wine maps `/` to drive `Z:`).
fn windows_path(path: &Path) -> String {
    format!("Z:{}", path.display()).replace('/', "\\")
}

fn json_lines(stdout: &str) -> Vec<serde_json::Value> {
    stdout
        .lines()
        .filter(|line| line.starts_with('{'))
        .map(|line| serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {line}")))
        .collect()
}

/// `rtrl.exe sim --headless --autopilot` on the oval, four times faster than real time, and the
/// address of its telemetry.
fn autopilot_feed() -> (common::Running, String) {
    start_sim_command(windows_rtrl(&[
        "sim",
        "--headless",
        "--autopilot",
        "--track",
        "oval",
        "--time-scale",
        "4",
    ]))
}

/// `[live]` for the sim window at `address` showing the oval.
fn live_config(dir: &Path, address: &str) -> PathBuf {
    let path = dir.join("live.toml");
    std::fs::write(
        &path,
        format!("[live]\ntelemetry = \"{address}\"\ntrack = \"oval\"\ntelemetry_timeout = 5.0\n"),
    )
    .unwrap();
    path
}

/// `rtrl.exe run --live --profile sim --policy P` with `[live]` at `address`.
fn drive_live(dir: &Path, address: &str) -> Output {
    let policy = shipped_oval_policy();
    let config = live_config(dir, address);
    windows_output(&[
        "--config",
        &windows_path(&config),
        "--device",
        "cpu",
        "run",
        "--live",
        "--profile",
        "sim",
        "--policy",
        &windows_path(&policy),
        "--json",
    ])
}

#[test]
#[ignore = "needs Wine and the Windows build: ./x test runs it"]
fn the_windows_sim_serves_telemetry_that_the_linux_client_reads_to_the_finish() {
    let (_sim, address) = autopilot_feed();
    let client = TelemetryClient::connect(&address).unwrap();
    let first = client.wait_newer(0, Duration::from_secs(20)).unwrap();
    let (mut newest, mut top_speed) = (first, 0.0f32);
    let deadline = Instant::now() + Duration::from_secs(60);
    while !newest.telemetry.is_finished() {
        assert!(Instant::now() < deadline, "no finish: {newest:?}");
        newest = client
            .wait_newer(newest.sequence, Duration::from_secs(5))
            .unwrap();
        top_speed = top_speed.max(newest.telemetry.speed);
    }
    // The extended frame's game clock and the distance give the lap's mean speed; the top speed
    // is above it in km/h (in m/s it would be 3.6 times lower).
    let seconds = f64::from(newest.game_time_ms.unwrap() - first.game_time_ms.unwrap()) / 1e3;
    let mean_kmh = 3.6 * f64::from(newest.telemetry.distance - first.telemetry.distance) / seconds;
    eprintln!(
        "finished after {seconds:.2} s of game time, mean {mean_kmh:.1} km/h, top {top_speed:.1} km/h"
    );
    assert!(
        f64::from(top_speed) > mean_kmh && mean_kmh > 30.0,
        "top {top_speed}, mean {mean_kmh}"
    );
}

#[test]
#[ignore = "needs Wine and the Windows build: ./x test runs it"]
fn the_windows_build_drives_a_policy_to_the_linux_lap_time() {
    let (config, policy) = (shipped_oval_config(), shipped_oval_policy());
    let args = |config: &str, run: &str| {
        [
            "--config", config, "--device", "cpu", "run", "--policy", run, "--json",
        ]
        .map(str::to_owned)
    };
    let linux = rtrl(
        &args(config.to_str().unwrap(), policy.to_str().unwrap())
            .each_ref()
            .map(String::as_str),
    );
    assert!(linux.status.success(), "{}", text(&linux.stderr));
    let windows = windows_output(
        &args(&windows_path(&config), &windows_path(&policy))
            .each_ref()
            .map(String::as_str),
    );
    assert!(windows.status.success(), "{}", text(&windows.stderr));
    let (linux, windows) = (
        json_lines(&text(&linux.stdout)),
        json_lines(&text(&windows.stdout)),
    );
    eprintln!("Linux {}\nWindows {}", linux[1], windows[1]);
    assert_eq!(windows[0]["finished"], true);
    let lap = |laps: &[serde_json::Value]| laps[0]["lap_time"].as_f64().unwrap();
    assert!(
        (lap(&windows) - lap(&linux)).abs() < 0.1,
        "Windows {} s, Linux {} s",
        lap(&windows),
        lap(&linux)
    );
}

#[test]
#[ignore = "needs Wine and the Windows build: ./x test runs it"]
fn the_windows_live_stack_finishes_the_oval_at_20_hz() {
    let _display = take_display().expect("a DISPLAY: ./x test starts Xvfb and openbox");
    let dir = tempfile::tempdir().unwrap();
    let (_sim, address) = start_sim_command(windows_rtrl(&["sim", "--track", "oval"]));
    focus_sim_window();
    let driven = drive_live(dir.path(), &address);
    assert!(driven.status.success(), "{}", text(&driven.stderr));
    let printed = json_lines(&text(&driven.stdout));
    let (lap, summary) = (&printed[0], &printed[1]);
    eprintln!("Windows live lap {lap}\nsummary {summary}");
    assert_eq!(lap["finished"], true, "{lap}");
    let timing = &summary["live_loop"];
    assert_eq!(timing["timeouts"], 0, "{timing}");
    let period = timing["mean_period_ms"].as_f64().unwrap();
    assert!((period - 50.0).abs() < 1.0, "20 Hz: {timing}");
    let lap_time = lap["lap_time"].as_f64().unwrap();
    let limit = summary["limit_lap_time"].as_f64().unwrap();
    assert!(
        lap_time > limit && lap_time < 3.0 * limit,
        "lap {lap_time} s, limit {limit} s"
    );
}

#[test]
#[ignore = "needs Wine and the Windows build: ./x test runs it"]
fn a_missing_window_a_wrong_size_and_a_silent_feed_are_refused_clearly_on_windows() {
    let _display = take_display().expect("a DISPLAY: ./x test starts Xvfb and openbox");
    let dir = tempfile::tempdir().unwrap();
    let refusal = |address: &str| {
        let out = drive_live(dir.path(), address);
        assert!(!out.status.success());
        text(&out.stderr)
    };
    let missing = refusal("127.0.0.1:1");
    assert!(missing.contains("no window titled `rtrl-sim`"), "{missing}");

    let (sim, address) = start_sim_command(windows_rtrl(&["sim", "--size", "640x360"]));
    focus_sim_window();
    let wrong = refusal(&address);
    assert!(
        wrong.contains("is 640×360, the pipeline expects 958×488"),
        "{wrong}"
    );
    drop(sim);

    let (_sim, _) = start_sim_command(windows_rtrl(&["sim"]));
    focus_sim_window();
    let silent = TcpListener::bind("127.0.0.1:0").unwrap();
    let quiet = refusal(&silent.local_addr().unwrap().to_string());
    assert!(quiet.contains("no fresh telemetry from"), "{quiet}");
}

#[test]
#[ignore = "needs Wine and the Windows build: ./x test runs it"]
fn a_windows_live_worker_feeds_a_linux_trainer_through_a_tls_nats_server() {
    let _display = take_display().expect("a DISPLAY: ./x test starts Xvfb and openbox");
    let dir = tempfile::tempdir().unwrap();
    // The credentials are written by the Windows program (atomic writes on Windows).
    let creds = dir.path().join("creds");
    let made = windows_output(&[
        "serve",
        "--gen-cert",
        &windows_path(&creds),
        "--worker",
        "windows",
    ]);
    assert!(made.status.success(), "{}", text(&made.stderr));
    // Wine writes files with the Linux umask's mode; the Linux side reads secrets only when
    // they are the owner's alone, as a user who copied them would make them.
    for file in [
        "server.key",
        "users",
        "trainer.credentials",
        "windows.credentials",
    ] {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(creds.join(file), std::fs::Permissions::from_mode(0o600)).unwrap();
    }
    let store = dir.path().join("store");
    let store = store.to_str().unwrap();
    let remote = |creds: &str, sep: &str| {
        format!(
            "seed = 5
[learner]
hidden = [32, 32]
batch_size = 32
[train]
steps = 400
start_steps = 100
checkpoint_every = 400
report_every = 100
[remote]
cert = \"{creds}{sep}server.crt\"
key = \"{creds}{sep}server.key\"
users = \"{creds}{sep}users\"
store = \"{store}\"
publish_every = 25
batch_steps = 25
# At the next step, not the next episode: a random driver's first live episode may outlast
# the run.
swap = \"immediate\"
"
        )
    };
    let linux_config = dir.path().join("remote.toml");
    std::fs::write(&linux_config, remote(creds.to_str().unwrap(), "/")).unwrap();
    let linux_config = linux_config.to_str().unwrap();
    let port = free_port();
    let _server = start_server(linux_config, port, &[]);
    let server_address = format!("localhost:{port}");
    let trainer_token = creds.join("trainer.credentials");
    let run = dir.path().join("run");
    let mut trainer = Spawned::start(&[
        "--config",
        linux_config,
        "--device",
        "cpu",
        "trainer",
        "--server",
        &server_address,
        "--credentials",
        trainer_token.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
    ]);

    let (_sim, address) = start_sim_command(windows_rtrl(&["sim", "--track", "oval"]));
    focus_sim_window();
    let windows_config = dir.path().join("worker.toml");
    std::fs::write(
        &windows_config,
        format!(
            "{}[live]\ntelemetry = \"{address}\"\ntrack = \"oval\"\n",
            remote(&windows_path(&creds).replace('\\', "\\\\"), "\\\\")
        ),
    )
    .unwrap();
    let mut worker = Spawned::start_command(windows_rtrl(&[
        "--config",
        &windows_path(&windows_config),
        "--device",
        "cpu",
        "worker",
        "--live",
        "--server",
        &server_address,
        "--credentials",
        &windows_path(&creds.join("windows.credentials")),
    ]));
    let status = trainer.wait_fed_by(&mut worker, Duration::from_secs(240));
    assert!(status.success(), "{:#?}", trainer.lines());
    worker.kill();
    let weights = worker.wait_for("weights v", Duration::from_secs(1));
    eprintln!(
        "the Windows worker: {weights}; the trainer: {:#?}",
        trainer.lines()
    );
    let episodes = std::fs::read_to_string(run.join("episodes.jsonl")).unwrap();
    assert!(
        episodes
            .lines()
            .any(|line| line.contains("\"worker\":\"windows\"")),
        "{episodes}"
    );
    assert!(run.join("policy.safetensors").exists());
}

#[test]
#[ignore = "needs Wine and the Windows build: ./x test runs it"]
fn the_windows_writers_write_what_linux_reads_and_replace_what_was_there() {
    let _display = take_display().expect("a DISPLAY: ./x test starts Xvfb and openbox");
    let dir = tempfile::tempdir().unwrap();
    // A reference path recorded twice to the same file, the second replacing the first: the
    // autopilot's lap in the synthetic world, then a lap of the Windows sim's feed as a
    // TrackMania map's path (`--map`).
    let path = dir.path().join("tracks").join("paths").join("M.path.json");
    let recorded = windows_rtrl(&["record", "--sim", "--track", "oval", "--out"])
        .arg(windows_path(&path))
        .output()
        .unwrap();
    assert!(recorded.status.success(), "{}", text(&recorded.stderr));
    let first = std::fs::read(&path).unwrap();
    let (feed, address) = autopilot_feed();
    let recorded = windows_rtrl(&["record", "--map", "M", "--telemetry", &address])
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert!(recorded.status.success(), "{}", text(&recorded.stderr));
    drop(feed);
    assert_ne!(
        std::fs::read(&path).unwrap(),
        first,
        "the feed's path replaced the first"
    );
    let reference = reward::ReferencePath::load(&path).unwrap();
    assert!(
        reference.points.len() > 100,
        "{} points",
        reference.points.len()
    );
    let left: Vec<_> = std::fs::read_dir(path.parent().unwrap())
        .unwrap()
        .map(|entry| entry.unwrap().file_name())
        .collect();
    assert_eq!(left, ["M.path.json"], "no temporary file is left");

    // Two seconds of the Windows sim window, captured by GDI.
    let (_sim, _) = start_sim_command(windows_rtrl(&["sim", "--track", "oval"]));
    focus_sim_window();
    let sequence = dir.path().join("frames");
    let captured = windows_output(&[
        "capture",
        "--out",
        &windows_path(&sequence),
        "--seconds",
        "2",
    ]);
    assert!(captured.status.success(), "{}", text(&captured.stderr));
    let frames = capture::Sequence::open(&sequence).unwrap();
    assert_eq!((frames.meta().width, frames.meta().height), (958, 488));
    assert!(
        frames.len() >= 30,
        "{} frames in 2 s at 20 fps",
        frames.len()
    );
}
