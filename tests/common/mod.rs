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

/// Runs `rtrl --config CONFIG --device cpu ARGS` to its end.
pub fn rtrl_on_cpu(config: &std::path::Path, args: &[&str]) -> Output {
    let config = config.to_str().expect("a UTF-8 path");
    let all: Vec<&str> = ["--config", config, "--device", "cpu"]
        .into_iter()
        .chain(args.iter().copied())
        .collect();
    rtrl(&all)
}

/// The config of an SAC policy trained in the synthetic env on the oval until it laps
/// (small networks; the budget is what this takes with seed 1 on this project's machines,
/// with the learner's values before the defaults of 23 December — one learning rate, γ 0.99,
/// τ 0.005, white exploration noise, the squared critic loss — which lap here where today's
/// slower actor and target had not lapped by 8,000 steps),
/// made to drive the `rtrl sim` window: through the keyboard's full-or-nothing controls, at
/// the window's frame size (trained analog at 256×128 it finished 6 of 14 live laps; so, 8 of 8).
pub const OVAL_TRAINING: &str = "seed = 1
[learner]
hidden = [64, 64]
batch_size = 64
actor_learning_rate = 0.0001
huber_delta = inf
gamma = 0.99
tau = 0.005
tau_final = 0.005
[train]
exploration_correlation = 0.0
updates_per_step = 1.0
steps = 8000
start_steps = 1000
eval_every = 1000
eval_episodes = 1
checkpoint_every = 4000
final_eval_episodes = 1
report_every = 1000
[sim]
controls = \"keyboard\"
width = 958
height = 488
";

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

impl Running {
    /// Sends it SIGINT, as Ctrl-C does, and waits for it to exit.
    pub fn interrupt(&mut self) -> std::process::ExitStatus {
        let sent = Command::new("kill")
            .args(["-INT", &self.0.id().to_string()])
            .status()
            .expect("run kill");
        assert!(sent.success());
        self.0.wait().expect("the interrupted process exits")
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `rtrl sim ARGS --port 0` and returns it with the telemetry address it printed.
pub fn start_sim(args: &[&str]) -> (Running, String) {
    let mut sim = Command::new(env!("CARGO_BIN_EXE_rtrl"));
    sim.arg("sim").args(args);
    start_sim_command(sim)
}

/// Starts `SIM --port 0` (an `rtrl sim` command, of this build or another) and returns it with
/// the telemetry address it printed.
pub fn start_sim_command(mut sim: Command) -> (Running, String) {
    let mut child = sim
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
    let deadline = Instant::now() + Duration::from_secs(20);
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

/// A child `rtrl` whose stdout lines are collected as they come; killed by PID on drop.
pub struct Spawned {
    pub process: Running,
    lines: std::sync::Arc<std::sync::Mutex<Vec<String>>>,
}

impl Spawned {
    /// Starts `rtrl ARGS` (stderr to the test's stderr, for its logs).
    pub fn start(args: &[&str]) -> Self {
        let mut rtrl = Command::new(env!("CARGO_BIN_EXE_rtrl"));
        rtrl.args(args);
        Self::start_command(rtrl)
    }

    /// Starts `command` (an `rtrl` of this build or another) the same way.
    pub fn start_command(mut command: Command) -> Self {
        let mut child = command
            .env_remove("RTRL_CONFIG")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start rtrl");
        let stdout = child.stdout.take().expect("piped stdout");
        let lines = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let collected = lines.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                collected.lock().unwrap().push(line);
            }
        });
        Self {
            process: Running(child),
            lines,
        }
    }

    pub fn lines(&self) -> Vec<String> {
        self.lines.lock().unwrap().clone()
    }

    /// The first line containing `pattern`, waiting for it up to `timeout`.
    pub fn wait_for(&self, pattern: &str, timeout: Duration) -> String {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(line) = self.lines().into_iter().find(|l| l.contains(pattern)) {
                return line;
            }
            assert!(
                Instant::now() < deadline,
                "no line with {pattern:?} within {timeout:?}: {:#?}",
                self.lines()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Sends SIGTERM (a clean stop) and waits for the exit, up to `timeout`.
    pub fn terminate(&mut self, timeout: Duration) -> std::process::ExitStatus {
        let pid = self.process.0.id().to_string();
        let _ = Command::new("kill").args(["-TERM", &pid]).status();
        self.wait(timeout)
    }

    /// Waits for the exit, up to `timeout` (then kills it and fails).
    pub fn wait(&mut self, timeout: Duration) -> std::process::ExitStatus {
        self.wait_unless_exited(None, timeout)
    }

    /// Waits for the exit like [`Self::wait`], failing at once if `feeder` (what this process
    /// waits on, e.g. the worker of a trainer) exits first.
    pub fn wait_fed_by(
        &mut self,
        feeder: &mut Spawned,
        timeout: Duration,
    ) -> std::process::ExitStatus {
        self.wait_unless_exited(Some(feeder), timeout)
    }

    fn wait_unless_exited(
        &mut self,
        mut feeder: Option<&mut Spawned>,
        timeout: Duration,
    ) -> std::process::ExitStatus {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(status) = self.process.0.try_wait().expect("wait") {
                // Let the reader thread take the last lines.
                std::thread::sleep(Duration::from_millis(100));
                return status;
            }
            if let Some(status) = feeder
                .as_mut()
                .and_then(|f| f.process.0.try_wait().expect("wait"))
            {
                panic!(
                    "what feeds it exited first ({status}; its stderr is above): {:#?}",
                    self.lines()
                );
            }
            assert!(
                Instant::now() < deadline,
                "still running after {timeout:?}: {:#?}",
                self.lines()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// SIGKILL: the process vanishes mid-whatever.
    pub fn kill(&mut self) {
        let _ = self.process.0.kill();
        let _ = self.process.0.wait();
    }
}

/// A raw connection to the sim's telemetry, reads timing out after 5 s.
pub fn telemetry_stream(address: &str) -> std::net::TcpStream {
    let stream = std::net::TcpStream::connect(address).expect("connect to the telemetry");
    stream
        .set_read_timeout(Some(Duration::from_secs(5)))
        .unwrap();
    stream
}

/// The next 44-byte telemetry frame.
pub fn read_frame(stream: &mut std::net::TcpStream) -> reward::Telemetry {
    use std::io::Read;
    let mut bytes = [0; reward::telemetry::FRAME_BYTES];
    stream
        .read_exact(&mut bytes)
        .expect("a whole 44-byte frame");
    reward::Telemetry::from_plain_bytes(&bytes)
}

/// The newest frame: reads until the socket has had nothing new for a moment.
pub fn newest_frame(stream: &mut std::net::TcpStream) -> reward::Telemetry {
    let mut frame = read_frame(stream);
    let started = Instant::now();
    while started.elapsed() < Duration::from_millis(150) {
        frame = read_frame(stream);
    }
    frame
}

/// The oval policy shipped to be watched: `policies/oval-keys.safetensors`, trained for the sim
/// window's key presses and frames by `policies/keys.toml` (the recipe of `OVAL_TRAINING`).
pub fn shipped_oval_policy() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("policies/oval-keys.safetensors")
}

/// The config `shipped_oval_policy` was trained with: `policies/keys.toml`.
pub fn shipped_oval_config() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("policies/keys.toml")
}

/// An SAC policy trained in the synthetic env on the oval until it laps (`OVAL_TRAINING`),
/// trained once per test binary: the folder, the training config and the run.
#[cfg(feature = "torch")]
pub fn oval_policy() -> &'static (tempfile::TempDir, std::path::PathBuf, std::path::PathBuf) {
    type Trained = (tempfile::TempDir, std::path::PathBuf, std::path::PathBuf);
    static POLICY: std::sync::OnceLock<Trained> = std::sync::OnceLock::new();
    POLICY.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let config = dir.path().join("train.toml");
        std::fs::write(&config, OVAL_TRAINING).unwrap();
        let run = dir.path().join("oval");
        let trained = rtrl_on_cpu(
            &config,
            &["train", "--track", "oval", "--out", run.to_str().unwrap()],
        );
        assert!(trained.status.success(), "{}", text(&trained.stderr));
        let stdout = text(&trained.stdout);
        assert!(stdout.contains("1/1 laps of oval finished"), "{stdout}");
        (dir, config, run)
    })
}

/// A loopback port nothing listens on (free when asked).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// `rtrl serve` (which becomes `nats-server`: its PID is the server's) listening on `port`,
/// waited for until it takes connections.
pub fn start_server(config: &str, port: u16, extra: &[&str]) -> Spawned {
    let listen = format!("127.0.0.1:{port}");
    let mut args = vec!["--config", config, "serve", "--listen", &listen];
    args.extend(extra);
    let mut server = Spawned::start(&args);
    let deadline = Instant::now() + Duration::from_secs(20);
    while std::net::TcpStream::connect(&listen).is_err() {
        if let Some(status) = server.process.0.try_wait().unwrap() {
            panic!("rtrl serve exited ({status}; its stderr is above)");
        }
        assert!(Instant::now() < deadline, "the server did not listen");
        std::thread::sleep(Duration::from_millis(50));
    }
    server
}

/// A run folder's TensorBoard scalars as the `tensorboard` package reads them: each tag's
/// `[step, value]` pairs, with at least one for each tag of `expected`. Python is the venv's
/// that `./x setup` wrote into `.cargo/config.toml` as `RTRL_PYTHON`.
pub fn tensorboard_scalars(run: &std::path::Path, expected: &[&str]) -> serde_json::Value {
    const READ: &str = "
import json, sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
events = EventAccumulator(sys.argv[1], size_guidance={'scalars': 0})
events.Reload()
print(json.dumps({tag: [[s.step, s.value] for s in events.Scalars(tag)]
                  for tag in events.Tags()['scalars']}))
";
    let python = std::env::var("RTRL_PYTHON")
        .expect("RTRL_PYTHON: the venv's Python with tensorboard (./x setup writes it)");
    let out = Command::new(&python)
        .args(["-c", READ])
        .arg(run)
        .output()
        .unwrap_or_else(|e| panic!("running {python}: {e}"));
    assert!(out.status.success(), "{}", text(&out.stderr));
    let scalars: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    for tag in expected {
        let points = scalars[tag].as_array().map_or(0, Vec::len);
        assert!(points > 0, "no {tag} in {scalars}");
    }
    scalars
}
