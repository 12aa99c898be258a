//! The synthetic env: observation layouts, the live loop's one-step action delay, rewards that
//! are the progress along the track's demonstration, determinism.

use env::sim::RacingSettings;
use env::{Controls, Env, Pipeline, SimConfig, SimEnv, Step};
use reward::EpisodeEnd;
use tracks::Autopilot;

fn env(pipeline: Pipeline, action_delay: usize) -> SimEnv {
    let settings = RacingSettings {
        pipeline,
        ..RacingSettings::default()
    };
    let config = SimConfig {
        action_delay,
        ..SimConfig::default()
    };
    SimEnv::new(&config, &settings, 0).unwrap()
}

#[test]
fn observations_have_the_documented_layout() {
    let mut lidar = env(Pipeline::Lidar, 1);
    // speed + 4 × 19 lidar + 2 actions × 3.
    assert_eq!(lidar.observation_space().float_len(), 83);
    let (observation, _) = lidar.reset(Some(0)).unwrap();
    assert_eq!(observation.floats.len(), 83);
    assert!(observation.images.is_none());
    // Standing on the start line of a track with black borders: every beam ends inside the
    // frame, at under 1.2 frame heights.
    assert!(
        observation.floats[1..77]
            .iter()
            .all(|&d| d > 0.0 && d < 1.2)
    );

    let mut images = env(Pipeline::Images, 1);
    let space = images.observation_space();
    assert_eq!(space.float_len(), 3 + 6);
    let shape = space.images.unwrap();
    assert_eq!((shape.depth, shape.side), (4, 64));
    let (observation, _) = images.reset(Some(0)).unwrap();
    let stack = observation.images.unwrap();
    assert_eq!(stack.len(), 4 * 64 * 64);
    // Reset fills the history with the first frame.
    assert_eq!(stack[..4096], stack[3 * 4096..]);
}

/// Steps `env` with `actions`, returning every step.
fn run(env: &mut SimEnv, actions: &[[f32; 3]]) -> Vec<Step> {
    env.reset(Some(5)).unwrap();
    actions.iter().map(|a| env.step(a).unwrap()).collect()
}

#[test]
fn by_default_an_action_shows_in_the_observation_one_step_later() {
    let gas = [1.0, 0.0, 0.0];
    let mut same = vec![gas; 30];
    let mut turned = same.clone();
    turned[29] = [1.0, 0.0, 1.0];
    same.push(gas);
    turned.push(gas);
    let mut delayed = env(Pipeline::Lidar, 1);
    let a = run(&mut delayed, &same);
    let b = run(&mut delayed, &turned);
    // Step 29 chose differently: its own observation is the same, the next one is not.
    let lidar = |step: &Step| step.observation.floats[..77].to_vec();
    assert_eq!(lidar(&a[29]), lidar(&b[29]));
    assert_ne!(lidar(&a[30]), lidar(&b[30]));
    // The action buffer already holds the choice.
    assert_ne!(
        a[29].observation.floats[77..],
        b[29].observation.floats[77..]
    );

    let mut immediate = env(Pipeline::Lidar, 0);
    let a = run(&mut immediate, &same);
    let b = run(&mut immediate, &turned);
    assert_ne!(lidar(&a[29]), lidar(&b[29]));
}

#[test]
fn the_reported_delay_is_how_many_observations_a_choice_stays_hidden_from() {
    let gas = [1.0, 0.0, 0.0];
    for action_delay in 0..=3 {
        let same = vec![gas; 35];
        let mut turned = same.clone();
        turned[29] = [1.0, 0.0, 1.0];
        let mut sim = env(Pipeline::Lidar, action_delay);
        let (a, b) = (run(&mut sim, &same), run(&mut sim, &turned));
        let lidar = |step: &Step| step.observation.floats[..77].to_vec();
        // Step 29's choice: hidden from the observations of steps 29 … 29 + d − 1 (x₁ … x_d
        // of a window from step 29), seen in the next.
        let hidden = (29..35)
            .take_while(|&k| lidar(&a[k]) == lidar(&b[k]))
            .count();
        let delays = a[29]
            .info
            .delays
            .expect("the synthetic track knows its delay");
        assert_eq!(
            (hidden, delays.omega + delays.alpha),
            (action_delay, action_delay),
            "action_delay = {action_delay}: {delays:?}"
        );
    }
}

#[test]
fn rewards_add_up_to_the_progress_along_the_path_and_the_finish() {
    let mut env = env(Pipeline::Lidar, 0);
    let pilot = Autopilot::new(env.world());
    let (_, info) = env.reset(Some(0)).unwrap();
    let start = info.path_index.unwrap();
    let mut total = 0.0;
    let last = loop {
        let action = pilot.act(env.world()).to_array();
        let step = env.step(&action).unwrap();
        total += step.reward;
        if step.done() {
            break step;
        }
    };
    assert!(last.terminated);
    assert_eq!(last.info.end, Some(EpisodeEnd::Finished));
    let lap = last.info.lap_time.unwrap();
    assert!((45.0..60.0).contains(&lap), "autopilot lap {lap:.2} s");
    let progress = (last.info.path_index.unwrap() - start) as f64 / 100.0;
    assert!(
        (total - (progress + 100.0)).abs() < 1e-9,
        "rewards {total} vs progress {progress} + finish"
    );
}

#[test]
fn the_same_seed_gives_the_same_episode_and_episodes_are_truncated() {
    let mut a = env(Pipeline::Images, 1);
    let mut b = env(Pipeline::Images, 1);
    let actions = vec![[0.8, 0.0, 0.3]; 50];
    let x = run(&mut a, &actions);
    let y = run(&mut b, &actions);
    assert_eq!(x, y);

    let config = SimConfig {
        ep_max_length: 20,
        ..SimConfig::default()
    };
    let mut short = SimEnv::new(&config, &RacingSettings::default(), 0).unwrap();
    short.reset(None).unwrap();
    let steps: Vec<bool> = (0..20)
        .map(|_| short.step(&[1.0, 0.0, 0.0]).unwrap().truncated)
        .collect();
    assert_eq!(steps.iter().filter(|&&t| t).count(), 1);
    assert!(steps[19]);
    assert!(short.step(&[1.0, 0.0, 0.0]).is_err());
}

/// Where the car is after 40 steps of `action` (from [`run`]'s start), under `controls`.
fn position_after(controls: Controls, action: [f32; 3]) -> [f64; 3] {
    let config = SimConfig {
        controls,
        ..SimConfig::default()
    };
    let mut env = SimEnv::new(&config, &RacingSettings::default(), 0).unwrap();
    let steps = run(&mut env, &[action; 40]);
    steps.last().unwrap().info.position.unwrap()
}

#[test]
fn keyboard_controls_drive_as_the_keys_the_keyboard_controller_would_hold() {
    use env::Controls::{Analog, Keyboard};
    // Half gas and a little right steer: through the keyboard, full gas and straight on.
    assert_eq!(
        position_after(Keyboard, [0.5, -1.0, 0.3]),
        position_after(Keyboard, [1.0, 0.0, 0.0])
    );
    assert_eq!(
        position_after(Keyboard, [0.2, -0.5, 0.6]),
        position_after(Analog, [1.0, 0.0, 1.0])
    );
    assert_ne!(
        position_after(Analog, [0.5, -1.0, 0.3]),
        position_after(Analog, [1.0, 0.0, 0.0])
    );
}
