//! The real-time loop's timing with the scripted world, which logs when each
//! action was sent and each observation captured. Timing tests run one at a time.

use std::io::Write;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use env::{CaptureTiming, Env, EnvError, RealTimeConfig, RealTimeEnv, ScriptedLog, ScriptedWorld};

static TIMING: Mutex<()> = Mutex::new(());

fn one_at_a_time() -> MutexGuard<'static, ()> {
    TIMING.lock().unwrap_or_else(|e| e.into_inner())
}

type Log = ScriptedLog;

/// A scripted world whose default action (−1) differs from every action the tests send.
fn scripted() -> (ScriptedWorld, Arc<Mutex<Log>>) {
    ScriptedWorld::new(vec![-1.0])
}

fn env_at(hz: f64) -> (RealTimeEnv<ScriptedWorld>, Arc<Mutex<Log>>) {
    let (interface, log) = scripted();
    let config = RealTimeConfig {
        ep_max_length: 100_000,
        ..RealTimeConfig::default().at_rate(hz)
    };
    (RealTimeEnv::new(interface, config).unwrap(), log)
}

fn ms(duration: Duration) -> f64 {
    duration.as_secs_f64() * 1e3
}

/// Action-sent times from step `from` on, in ms after the first of them.
fn starts(log: &Mutex<Log>) -> Vec<f64> {
    let log = log.lock().unwrap();
    let first = log.sent[0].0;
    log.sent.iter().map(|(t, _)| ms(*t - first)).collect()
}

fn mean_period_at(hz: f64, steps: usize) {
    let (mut env, log) = env_at(hz);
    env.reset(None).unwrap();
    for k in 0..steps {
        env.step(&[k as f32]).unwrap();
    }
    let starts = starts(&log);
    let mean = (starts[starts.len() - 1] - starts[0]) / (starts.len() - 1) as f64;
    let nominal = 1000.0 / hz;
    assert!(
        (mean - nominal).abs() < 0.02 * nominal,
        "{hz} Hz: mean period {mean:.3} ms, nominal {nominal:.3} ms"
    );
    let stats = env.benchmarks().time_step;
    assert!((stats.mean() * 1e3 - nominal).abs() < 0.02 * nominal);
    assert_eq!(env.benchmarks().timeouts, 0);
}

#[test]
fn mean_step_period_is_within_2_percent_at_20_hz() {
    let _one = one_at_a_time();
    mean_period_at(20.0, 60);
}

#[test]
fn mean_step_period_is_within_2_percent_at_100_hz() {
    let _one = one_at_a_time();
    mean_period_at(100.0, 300);
}

#[test]
fn observations_are_captured_at_the_configured_offset() {
    let _one = one_at_a_time();
    for hz in [20.0, 100.0] {
        let (mut env, log) = env_at(hz);
        env.reset(None).unwrap();
        for k in 0..100 {
            env.step(&[k as f32]).unwrap();
        }
        assert_eq!(env.benchmarks().timeouts, 0);
        let offset = env.config().obs_capture * 1e3;
        let period = env.config().time_step * 1e3;
        let log = log.lock().unwrap();
        // The clock starts as the reset sends the default action; step k starts k periods on.
        let clock = log.sent[0].0;
        // How late each capture came after its due time, k periods and the offset on.
        let mut lateness: Vec<f64> = log
            .captured
            .iter()
            .enumerate()
            .map(|(k, captured)| ms(*captured - clock) - k as f64 * period - offset)
            .collect();
        lateness.sort_by(f64::total_cmp);
        let (earliest, median, latest) = (
            lateness[0],
            lateness[lateness.len() / 2],
            lateness[lateness.len() - 1],
        );
        // What is tested is where in the step the capture falls, not how fast the machine is.
        // A loaded machine only delays captures (85/100 within 1 ms, the worst 2.1 ms late, in
        // one CI run; fewer within 1 ms on a busier one), so: none early (a capture timed from
        // the step's start would be the offset early), the median within 1 ms (one at the
        // step's end would be 2 ms late at 100 Hz, 10 ms at 20 Hz), none half a period late.
        assert!(
            earliest > -0.5 && median < 1.0 && latest < 0.5 * period,
            "{hz} Hz: captures due {offset} ms into the step came {earliest:.3} / {median:.3} / \
             {latest:.3} ms late (earliest / median / latest)"
        );
    }
}

#[test]
fn a_late_call_is_absorbed_by_a_shorter_next_step() {
    let _one = one_at_a_time();
    let (mut env, log) = env_at(20.0);
    env.reset(None).unwrap();
    for k in 0..5 {
        env.step(&[k as f32]).unwrap();
    }
    // Inference takes 70 ms: the call comes 20 ms after the step's end, within the 50 ms
    // timeout.
    std::thread::sleep(Duration::from_millis(70));
    for k in 5..8 {
        env.step(&[k as f32]).unwrap();
    }
    let starts = starts(&log);
    // Sent: reset's default, steps 0..4 on the grid, step 5 20 ms late, then on the grid again.
    let late = 6;
    let before = starts[late] - starts[late - 1];
    let after = starts[late + 1] - starts[late];
    assert!(
        (before - 70.0).abs() < 3.0,
        "late step started {before:.2} ms after the one before"
    );
    assert!(
        (after - 30.0).abs() < 3.0,
        "the next step lasted {after:.2} ms"
    );
    let grid = starts[late + 1] - starts[late - 1];
    assert!(
        (grid - 100.0).abs() < 2.0,
        "back on the grid: {grid:.2} ms for two steps"
    );
    assert_eq!(env.benchmarks().timeouts, 0);
}

/// A `tracing` writer into a shared buffer.
#[derive(Clone, Default)]
struct Captured(Arc<Mutex<Vec<u8>>>);

impl Write for Captured {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(bytes);
        Ok(bytes.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

#[test]
fn a_call_past_the_timeout_restarts_the_clock_and_warns() {
    let _one = one_at_a_time();
    let output = Captured::default();
    let writer = output.clone();
    let subscriber = tracing_subscriber::fmt()
        .with_writer(move || writer.clone())
        .with_ansi(false)
        .finish();
    let (mut env, log) = env_at(20.0);
    tracing::subscriber::with_default(subscriber, || {
        env.reset(None).unwrap();
        for k in 0..3 {
            env.step(&[k as f32]).unwrap();
        }
        // 120 ms past the step's end: more than timeout_factor (1) × 50 ms.
        std::thread::sleep(Duration::from_millis(170));
        for k in 3..6 {
            env.step(&[k as f32]).unwrap();
        }
    });
    assert_eq!(env.benchmarks().timeouts, 1);
    let text = String::from_utf8(output.0.lock().unwrap().clone()).unwrap();
    assert!(text.contains("time step timed out"), "log: {text}");
    let starts = starts(&log);
    let late = 4;
    let gap = starts[late] - starts[late - 1];
    let next = starts[late + 1] - starts[late];
    assert!(
        (gap - 170.0).abs() < 3.0,
        "the late step started after {gap:.2} ms"
    );
    assert!(
        (next - 50.0).abs() < 2.0,
        "the restarted clock gave a {next:.2} ms step"
    );
}

#[test]
fn the_action_buffer_truncation_and_wait_follow_the_config() {
    let _one = one_at_a_time();
    let (interface, log) = scripted();
    let config = RealTimeConfig {
        time_step: 0.01,
        obs_capture: 0.005,
        act_buf_len: 3,
        ep_max_length: 4,
        ..RealTimeConfig::default()
    };
    let mut env = RealTimeEnv::new(interface, config).unwrap();
    assert_eq!(env.observation_space().float_len(), 4);
    let (first, _) = env.reset(None).unwrap();
    assert_eq!(first.floats, vec![0.0, -1.0, -1.0, -1.0]);
    let step = env.step(&[0.5]).unwrap();
    // The observation captured during the first step, the buffer with the action just sent.
    assert_eq!(step.observation.floats, vec![1.0, -1.0, -1.0, 0.5]);
    for k in 1..4 {
        let step = env.step(&[k as f32]).unwrap();
        assert_eq!(step.truncated, k == 3);
    }
    assert!(matches!(env.step(&[0.0]), Err(EnvError::EpisodeOver)));
    assert_eq!(
        log.lock().unwrap().waits,
        1,
        "wait_on_done pauses the world once"
    );
    let (first, _) = env.reset(None).unwrap();
    assert_eq!(
        first.floats,
        vec![0.0, -1.0, -1.0, -1.0],
        "reset refills the buffer"
    );
    assert!(matches!(
        env.step(&[0.0, 1.0]),
        Err(EnvError::ActionSize {
            expected: 1,
            got: 2
        })
    ));
}

#[test]
fn after_a_pause_the_clock_restarts_without_a_timeout() {
    let _one = one_at_a_time();
    let (mut env, log) = env_at(20.0);
    env.reset(None).unwrap();
    env.step(&[0.0]).unwrap();
    env.pause().unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let step = env.step(&[1.0]).unwrap();
    assert_eq!(
        step.observation.floats[0], 2.0,
        "the step in flight before the wait"
    );
    env.step(&[2.0]).unwrap();
    assert_eq!(env.benchmarks().timeouts, 0);
    assert_eq!(log.lock().unwrap().waits, 1);
}

fn continuous(hz: f64, act_buf_len: usize, ep_max_length: usize) -> RealTimeConfig {
    RealTimeConfig {
        capture: CaptureTiming::Continuous,
        act_buf_len,
        ep_max_length,
        ..RealTimeConfig::default().at_rate(hz)
    }
}

#[test]
fn continuous_capture_holds_the_period_when_a_capture_outlasts_the_step_and_measures_its_delay() {
    let _one = one_at_a_time();
    // Each observation takes 15 ms; the loop runs at 100 Hz (10 ms steps).
    let slow = || {
        ScriptedWorld::new(vec![-1.0])
            .0
            .with_observe_time(Duration::from_millis(15))
    };
    let stepped = RealTimeConfig {
        ep_max_length: 100_000,
        ..RealTimeConfig::default().at_rate(100.0)
    };
    let mut env = RealTimeEnv::new(slow(), stepped).unwrap();
    env.reset(None).unwrap();
    for k in 0..50 {
        env.step(&[k as f32]).unwrap();
    }
    let step_mode_period = env.benchmarks().time_step.mean();
    assert!(
        step_mode_period > 0.012,
        "step mode waits for each capture: {:.2} ms",
        step_mode_period * 1e3
    );

    let mut env = RealTimeEnv::new(slow(), continuous(100.0, 4, 100_000)).unwrap();
    let (first, _) = env.reset(None).unwrap();
    let mut count = first.floats[0];
    let mut fresh = 0;
    for k in 0..200 {
        let step = env.step(&[k as f32]).unwrap();
        let now = step.observation.floats[0];
        // Every capture's reward (1 each) arrives, none twice: a step earns what it skipped.
        assert_eq!(step.reward, f64::from(now - count), "step {k}");
        if now > count {
            fresh += 1;
        }
        count = now;
        let delays = step
            .info
            .delays
            .expect("continuous capture measures delays");
        assert!(
            (1..=3).contains(&delays.omega),
            "a 15 ms capture is 1 to 3 steps old at 100 Hz: {delays:?}"
        );
        assert_eq!((delays.alpha, delays.kappa), (1, 0));
    }
    let b = env.benchmarks();
    let period = b.time_step.mean();
    assert!(
        (period - 0.01).abs() < 0.0002,
        "the control loop keeps 100 Hz: {:.3} ms",
        period * 1e3
    );
    assert_eq!(b.timeouts, 0);
    assert!(
        (120..=140).contains(&fresh),
        "one new observation per 15 ms: {fresh} of 200 steps had one"
    );
    let age = b.observation_age(0.5);
    assert!((0.015..0.035).contains(&age), "median age {age}");
}

#[test]
fn continuous_capture_restarts_with_each_episode_and_stops_at_its_end() {
    let _one = one_at_a_time();
    let (interface, log) = scripted();
    let mut env = RealTimeEnv::new(interface, continuous(50.0, 2, 20)).unwrap();
    for episode in 0..3 {
        let (first, _) = env.reset(None).unwrap();
        assert_eq!(first.floats[0], 0.0, "episode {episode} starts afresh");
        let mut total = 0.0;
        let mut last = None;
        for k in 0..20 {
            let step = env.step(&[k as f32]).unwrap();
            total += step.reward;
            last = Some(step);
        }
        let last = last.unwrap();
        assert!(last.truncated);
        assert_eq!(total, f64::from(last.observation.floats[0]));
        assert!(
            (18.0..=21.0).contains(&total),
            "a capture a step, from {:.0}% into the first: {total}",
            0.8 * 100.0
        );
        assert!(matches!(env.step(&[0.0]), Err(EnvError::EpisodeOver)));
    }
    let b = env.benchmarks();
    assert_eq!(b.timeouts, 0);
    eprintln!(
        "ages p10 {} p50 {} p90 {} omega {:?}",
        b.observation_age(0.1),
        b.observation_age(0.5),
        b.observation_age(0.9),
        b.omega_counts
    );
    // Captures are timed to be done just before the step ends that take them.
    assert!(
        b.observation_age(0.5) < 0.005,
        "a fast capture is a few ms old when taken: {}",
        b.observation_age(0.5)
    );
    let captured = {
        let log = log.lock().unwrap();
        assert_eq!(log.waits, 3, "each truncation pauses the world");
        log.captured.len()
    };
    // The stream is halted at each episode's end: nothing is captured past it.
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(captured, log.lock().unwrap().captured.len());
}

#[test]
fn a_late_call_does_not_age_the_observation_it_returns() {
    let _one = one_at_a_time();
    // 50 Hz (20 ms steps), captures of 30 ms; every other call comes 10 ms after its step's
    // end (within the 3-step timeout), and that lateness must not age the observation.
    let (interface, log) = ScriptedWorld::new(vec![-1.0]);
    let interface = interface.with_observe_time(Duration::from_millis(30));
    let config = RealTimeConfig {
        timeout_factor: 3.0,
        ..continuous(50.0, 6, 100_000)
    };
    let mut env = RealTimeEnv::new(interface, config).unwrap();
    env.reset(None).unwrap();
    let (mut exact, mut steps) = (0, 0);
    for k in 0..120 {
        if k % 2 == 1 {
            std::thread::sleep(Duration::from_millis(30));
        }
        let step = env.step(&[k as f32]).unwrap();
        let omega = step
            .info
            .delays
            .expect("continuous capture measures ω")
            .omega;
        // The true ω: the actions sent (each at its step's start) after the capture began,
        // before the one this call sends.
        let log = log.lock().unwrap();
        let count = step.observation.floats[0] as usize;
        if count == 0 {
            continue; // the reset's observation, while the first capture is still under way
        }
        let captured = log.captured[count - 1];
        let before_this_call = &log.sent[..log.sent.len() - 1];
        let sent_after = before_this_call
            .iter()
            .filter(|(at, _)| *at > captured)
            .count();
        assert!(
            omega <= sent_after,
            "step {k}: ω = {omega}, but only {sent_after} actions went out after the capture"
        );
        exact += usize::from(omega == sent_after);
        steps += 1;
    }
    assert!(
        exact * 50 >= steps * 49,
        "ω exact in {exact} of {steps} steps"
    );
}

#[test]
fn the_report_counts_the_steps_of_every_episode_and_no_period_across_a_reset() {
    let _one = one_at_a_time();
    let (interface, _log) = scripted();
    let config = RealTimeConfig {
        ep_max_length: 4,
        ..RealTimeConfig::default().at_rate(100.0)
    };
    let mut env = RealTimeEnv::new(interface, config).unwrap();
    for _ in 0..3 {
        env.reset(None).unwrap();
        for k in 0..4 {
            env.step(&[k as f32]).unwrap();
        }
    }
    assert_eq!(env.benchmarks().report().steps, 12);
    assert_eq!(
        env.benchmarks().time_step.count(),
        9,
        "3 periods per episode"
    );
}
