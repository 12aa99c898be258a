//! A stopped worker lets go of its env's controls before it spends up to 10 s sending what
//! it buffered: a live game must not drive on with keys held while samples drain.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use env::{ActionSpace, Env, EnvError, Info, Observation, ObservationSpace, Pendulum, Step};
use remote::credentials::Key;
use remote::signing::SigningKey;
use remote::{
    Credentials, RemoteConfig, Role, Transport, WorkerLink, WorkerSettings, new_token, worker,
};

/// The pendulum, raising `stop` after `stop_after` steps and noting when it was paused.
struct PausedWhen<'a> {
    pendulum: Pendulum,
    steps: usize,
    stop_after: usize,
    stop: &'a AtomicBool,
    stopped_at: Option<Instant>,
    paused_at: Option<Instant>,
}

impl Env for PausedWhen<'_> {
    fn observation_space(&self) -> ObservationSpace {
        self.pendulum.observation_space()
    }
    fn action_space(&self) -> ActionSpace {
        self.pendulum.action_space()
    }
    fn reset(&mut self, seed: Option<u64>) -> Result<(Observation, Info), EnvError> {
        self.pendulum.reset(seed)
    }
    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        self.steps += 1;
        if self.steps == self.stop_after {
            self.stop.store(true, Ordering::Relaxed);
            self.stopped_at = Some(Instant::now());
        }
        self.pendulum.step(action)
    }
    fn pause(&mut self) -> Result<(), EnvError> {
        self.paused_at.get_or_insert_with(Instant::now);
        Ok(())
    }
}

#[test]
fn a_stopped_worker_lets_go_of_the_controls_before_it_drains_its_buffer() {
    // Nothing listens on the server's address: every batch stays buffered, and the drain
    // waits its whole 10 s.
    let unused = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let server = unused.local_addr().unwrap().to_string();
    drop(unused);
    let link = WorkerLink::Nats {
        server,
        credentials: Box::new(Credentials {
            role: Role::Worker,
            user: "stopped".into(),
            token: new_token(),
            key: Key::Weights(SigningKey::from_bytes(&[1; 32]).verifying_key()),
            transport: Transport::Insecure,
        }),
    };
    let settings = WorkerSettings {
        name: "stopped".into(),
        config: RemoteConfig::default(),
        seed: 0,
        max_rate: None,
        episodes: None,
        verify_samples: false,
        exploration_correlation: 0.0,
    };
    let stop = AtomicBool::new(false);
    let mut env = PausedWhen {
        pendulum: Pendulum::new(200, 0),
        steps: 0,
        stop_after: 50,
        stop: &stop,
        stopped_at: None,
        paused_at: None,
    };
    let report = worker::run(&mut env, &settings, link, &stop, |_| {}).unwrap();
    let returned = Instant::now();
    assert_eq!(report.steps, 50);
    assert!(report.unsent_batches > 0, "{report:?}");
    let (stopped, paused) = (env.stopped_at.unwrap(), env.paused_at.expect("paused"));
    // Paused at once, then the drain's 10 s (margins wide: seconds against milliseconds).
    assert!(
        paused - stopped < Duration::from_secs(2),
        "{:?}",
        paused - stopped
    );
    assert!(
        returned - paused > Duration::from_secs(5),
        "{:?}",
        returned - paused
    );
}
