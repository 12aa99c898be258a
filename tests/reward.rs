//! The progress reward on telemetry recorded from the synthetic world.

use std::sync::Arc;

use reward::{EpisodeEnd, ProgressReward, ReferencePath, RewardConfig, Telemetry};
use tracks::{Autopilot, CarParams, World};

/// The autopilot's lap on `track`: the telemetry of every physics step (for the path) and of
/// every 50 ms step (what an environment sees).
fn autopilot_lap(track: &str) -> (Vec<Telemetry>, Vec<Telemetry>) {
    let mut world = World::new(Arc::new(tracks::find(track).unwrap()), CarParams::default());
    let pilot = Autopilot::new(&world);
    let (mut dense, mut steps) = (vec![world.telemetry()], vec![]);
    while world.finish_time().is_none() {
        let action = pilot.act(&world);
        for _ in 0..10 {
            world.physics_step(action);
            dense.push(world.telemetry());
        }
        steps.push(world.telemetry());
    }
    (dense, steps)
}

#[test]
fn a_clean_lap_earns_the_path_length_over_ten_metres_plus_the_finish() {
    let (dense, steps) = autopilot_lap("classic");
    let positions: Vec<_> = dense.iter().map(Telemetry::position).collect();
    let path = ReferencePath::resample(&positions, 0.1, "autopilot").unwrap();
    let mut reward = ProgressReward::new(&path, RewardConfig::default());
    let (mut progress, mut finish, mut end) = (0.0, 0.0, None);
    for telemetry in &steps {
        let step = reward.step(telemetry.position(), telemetry.is_finished());
        progress += step.progress;
        finish += step.finish;
        end = step.end;
        assert!(
            step.end.is_none() || telemetry.is_finished(),
            "ended early: {step:?}"
        );
    }
    assert_eq!(end, Some(EpisodeEnd::Finished));
    assert_eq!(finish, 100.0);
    assert!(
        (progress - path.length / 10.0).abs() < 0.2,
        "{progress} vs {}",
        path.length / 10.0
    );
}

#[test]
fn a_crash_and_stall_ends_the_episode_for_lack_of_progress() {
    let track = Arc::new(tracks::find("oval").unwrap());
    let (dense, _) = autopilot_lap("oval");
    let path = ReferencePath::resample(
        &dense.iter().map(Telemetry::position).collect::<Vec<_>>(),
        0.1,
        "autopilot",
    )
    .unwrap();
    let mut reward = ProgressReward::new(&path, RewardConfig::default());
    let mut world = World::new(track, CarParams::default());
    let mut ended = None;
    for step in 0..400u32 {
        // 2 s flat out, 1 s flat out steering hard left into the wall, then brake to a stop
        // and stay there.
        let action = match step {
            0..40 => control::Action::new(1.0, 0.0, 0.0),
            40..60 => control::Action::new(1.0, 0.0, -1.0),
            _ if world.state().speed > 0.3 => control::Action::new(0.0, 1.0, 0.0),
            _ => control::Action::default(),
        };
        world.advance(action, 0.05);
        let telemetry = world.telemetry();
        if let Some(end) = reward.step(telemetry.position(), false).end {
            ended = Some((step, end));
            break;
        }
    }
    let (step, end) = ended.expect("the episode ends");
    assert_eq!(end, EpisodeEnd::NoProgress);
    assert!(world.wall_contacts() > 0, "it crashed");
    assert!(world.state().speed.abs() < 0.5, "and stalled");
    assert!((70..120).contains(&step), "ended at step {step}");
}

#[test]
fn a_step_without_progress_costs_the_penalty_and_one_with_progress_does_not() {
    let path = ReferencePath::resample(&[[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]], 0.1, "line").unwrap();
    let config = RewardConfig {
        no_progress_penalty: 0.25,
        ..RewardConfig::default()
    };
    let mut reward = ProgressReward::new(&path, config);
    let standing = reward.step([0.0, 0.0, 0.0], false);
    assert_eq!((standing.progress, standing.penalty), (0.0, 0.25));
    assert_eq!(standing.total, -0.25);
    let moving = reward.step([1.0, 0.0, 0.0], false);
    assert!((moving.progress - 0.1).abs() < 1e-9, "{moving:?}");
    assert_eq!((moving.penalty, moving.total), (0.0, moving.progress));
    // The reference's rule: standing costs nothing.
    let mut reference = ProgressReward::new(&path, RewardConfig::default());
    assert_eq!(reference.step([0.0, 0.0, 0.0], false).total, 0.0);
}

/// A straight along +x with a detour of `depth` metres: at x = 0 the path goes `depth` north,
/// 5 m east and back south, then on east.
fn detour(depth: f64) -> ReferencePath {
    let mut corners = vec![[-50.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, depth]];
    corners.extend([[5.0, 0.0, depth], [5.0, 0.0, 0.0], [50.0, 0.0, 0.0]]);
    ReferencePath::resample(&corners, 0.1, "detour").unwrap()
}

#[test]
fn a_cut_is_rewarded_up_to_the_look_ahead_and_not_beyond() {
    // Cutting the detour: from just before it to just after it. Searching forward, the
    // distance first grows for about `depth` / 0.1 points: within the look-ahead of 500 the
    // cut is found, beyond it it is not.
    for (depth, found) in [(10.0, true), (60.0, false)] {
        let path = detour(depth);
        let mut reward = ProgressReward::new(&path, RewardConfig::default());
        reward.step([-0.5, 0.0, 0.0], false);
        let before = reward.index();
        let cut = reward.step([5.5, 0.0, 0.0], false);
        let skipped = ((2.0 * depth + 5.0) / 0.1) as usize;
        if found {
            assert!(cut.index >= before + skipped, "{cut:?}");
            assert!((cut.progress - (cut.index - before) as f64 / 100.0).abs() < 1e-9);
        } else {
            // Only up to the start of the detour (50 m from the path's start, point 500).
            assert!(
                cut.index <= 500 && cut.progress < 0.1,
                "a cut past the look-ahead earns nothing: {cut:?}"
            );
        }
    }
}

#[test]
fn committed_paths_follow_their_tracks() {
    for name in ["classic", "oval", "technical", "long"] {
        let file = format!(
            "{}/tracks/paths/{name}.path.json",
            env!("CARGO_MANIFEST_DIR")
        );
        let path = ReferencePath::load(std::path::Path::new(&file)).unwrap();
        let track = tracks::find(name).unwrap();
        assert!(
            (path.length - track.race_length).abs() < 0.01 * track.race_length,
            "{name}: {}",
            path.length
        );
        for point in path.points.iter().step_by(100) {
            let lateral = track.project([point[0], point[2]]).lateral;
            assert!(
                lateral.abs() < track.half_width - 1.0,
                "{name}: path point {point:?} off the road"
            );
        }
    }
}
