//! Helpers of the tests that run the `rtrl` binary, some of them `rtrl sim` on the X display.

#![allow(dead_code)] // each test binary uses its own share of the helpers

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// Runs the `rtrl` binary to its end (without a config from the environment).
pub fn rtrl(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rtrl"))
        .args(args)
        .env_remove("RTRL_CONFIG")
        .output()
        .expect("run the rtrl binary")
}

pub fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// Tests that open windows on the shared X display take turns, so that none covers another's.
static DISPLAY: std::sync::Mutex<()> = std::sync::Mutex::new(());

pub fn take_display() -> Option<std::sync::MutexGuard<'static, ()>> {
    if std::env::var_os("DISPLAY").is_none() {
        eprintln!("skipped: no DISPLAY (./x test starts Xvfb and openbox)");
        return None;
    }
    Some(
        DISPLAY
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner()),
    )
}

/// A child process killed (by PID) and reaped when the test ends, pass or fail.
pub struct Running(pub Child);

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `rtrl sim ARGS --port 0` and returns it with the telemetry address it printed.
pub fn start_sim(args: &[&str]) -> (Running, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_rtrl"))
        .arg("sim")
        .args(args)
        .args(["--port", "0"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("start rtrl sim");
    let stdout = child.stdout.take().expect("piped stdout");
    let running = Running(child);
    let mut line = String::new();
    BufReader::new(stdout)
        .read_line(&mut line)
        .expect("first line");
    let address = line
        .trim()
        .rsplit_once("telemetry on ")
        .map(|(_, address)| address.to_owned())
        .unwrap_or_else(|| panic!("no telemetry address in {line:?}"));
    (running, address)
}

pub fn xdotool(args: &[&str]) -> String {
    let out = Command::new("xdotool")
        .args(args)
        .output()
        .expect("xdotool (apt package xdotool)");
    assert!(
        out.status.success(),
        "xdotool {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).trim().to_owned()
}

pub fn focus_sim_window() {
    let deadline = Instant::now() + Duration::from_secs(10);
    let window = loop {
        let found = Command::new("xdotool")
            .args(["search", "--name", "^rtrl-sim$"])
            .output()
            .expect("xdotool (apt package xdotool)");
        let found = String::from_utf8_lossy(&found.stdout).trim().to_owned();
        if let Some(id) = found.lines().next() {
            break id.to_owned();
        }
        assert!(Instant::now() < deadline, "no rtrl-sim window");
        std::thread::sleep(Duration::from_millis(100));
    };
    xdotool(&["windowactivate", "--sync", &window]);
}
