//! Demonstrations: the autopilot's recorded lap, replayed into the replay memory, gives exactly
//! the transitions the synthetic env gives when driven with the recorded actions.

use std::collections::HashMap;
use std::time::Instant;

use capture::{Frame, Sequence, SequenceWriter};
use env::observation::Pipeline;
use env::record_autopilot;
use env::sim::{RacingSettings, SimConfig, SimEnv, reference_path};
use env::{Env, Observation};
use learn::ReplayMemory;
use learn::demonstration::{DemonstrationError, prefill};
use policy::InputShape;
use tch::Tensor;

fn floats(state: &HashMap<String, Tensor>, name: &str) -> Vec<f32> {
    Vec::<f32>::try_from(state[name].flatten(0, -1)).unwrap()
}

fn replays_exactly(pipeline: Pipeline) {
    let config = SimConfig::default();
    let settings = RacingSettings {
        pipeline,
        ..RacingSettings::default()
    };
    let dir = tempfile::tempdir().unwrap();
    let recorded = dir.path().join("lap");
    let summary = record_autopilot(&config, &settings, 3, &recorded).unwrap();
    assert!(summary.finished, "the autopilot finishes: {summary:?}");

    // The env itself, driven with the recorded actions from the same start.
    let sequence = Sequence::open(&recorded).unwrap();
    assert_eq!(
        sequence.len(),
        summary.steps + 1,
        "a frame per step and the last one"
    );
    let mut env = SimEnv::new(&config, &settings, 3).unwrap();
    let (mut observation, _) = env.reset(Some(3)).unwrap();
    let mut expected: Vec<(Observation, f32, Observation)> = Vec::new();
    for record in &sequence.records()[..summary.steps] {
        let step = env.step(&record.action.unwrap()).unwrap();
        expected.push((observation, step.reward as f32, step.observation.clone()));
        observation = step.observation;
    }

    let space = env.observation_space();
    let mut memory = ReplayMemory::new(5_000, InputShape::from(&space), 3);
    let path = reference_path(env.world().track()).unwrap();
    let replayed = prefill(&mut memory, &recorded, &settings, &path).unwrap();
    assert_eq!(replayed.steps, summary.steps);
    assert!(replayed.finished);
    assert!((replayed.episode_return - summary.episode_return).abs() < 1e-6);

    let state: HashMap<String, Tensor> = memory.state().into_iter().collect();
    let width = space.float_len();
    let (x, rewards, next) = (
        floats(&state, "observations"),
        floats(&state, "rewards"),
        floats(&state, "next_observations"),
    );
    for (k, (observation, reward, next_observation)) in expected.iter().enumerate() {
        let row = k * width..(k + 1) * width;
        assert_eq!(x[row.clone()], observation.floats[..], "x of step {k}");
        assert_eq!(rewards[k], *reward, "r of step {k}");
        assert_eq!(next[row], next_observation.floats[..], "x′ of step {k}");
    }
    let ends = floats(&state, "ends");
    assert_eq!(ends.iter().filter(|&&end| end == 1.0).count(), 1);
    assert_eq!(ends.last(), Some(&1.0), "the finish ends the demonstration");
    if pipeline == Pipeline::Images {
        // One stored frame a step (plus the first), and each stack as the env showed it.
        assert!(memory.frames_held().unwrap() <= summary.steps as u64 + 1);
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
        let batch = memory.sample(16, &mut rng, tch::Device::Cpu);
        let steps = Vec::<f32>::try_from(&batch.rewards).unwrap();
        let stacks = batch.next_observations.images.unwrap();
        let width = space.float_len() as i64;
        for (i, step) in steps.iter().enumerate() {
            let floats =
                Vec::<f32>::try_from(batch.next_observations.floats.select(0, i as i64)).unwrap();
            assert_eq!(floats.len() as i64, width);
            let bytes = Vec::<u8>::try_from(stacks.select(0, i as i64).flatten(0, -1)).unwrap();
            // The recorded steps this one could be (same reward and floats): one has its stack.
            let same_stack = expected
                .iter()
                .filter(|(_, r, n)| r == step && n.floats == floats)
                .any(|(_, _, n)| n.images.as_ref() == Some(&bytes));
            assert!(same_stack, "sample {i}: its stack of x′ is the env's");
        }
    }
}

#[test]
fn the_autopilots_recorded_lap_replays_into_the_lidar_envs_transitions() {
    replays_exactly(Pipeline::Lidar);
}

#[test]
fn the_autopilots_recorded_lap_replays_into_the_image_envs_transitions() {
    replays_exactly(Pipeline::Images);
}

#[test]
fn a_recording_without_telemetry_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("frames-only");
    let mut writer = SequenceWriter::create(&out, "test").unwrap();
    for _ in 0..3 {
        let frame = Frame::from_rgba(16, 8, vec![90; 16 * 8 * 4], Instant::now()).unwrap();
        writer.push(&frame, None, None).unwrap();
    }
    writer.finish().unwrap();
    let settings = RacingSettings::default();
    let track = std::sync::Arc::new(tracks::find("classic").unwrap());
    let path = reference_path(&track).unwrap();
    let mut memory = ReplayMemory::new(10, InputShape::floats(83), 3);
    let error = prefill(&mut memory, &out, &settings, &path).unwrap_err();
    assert!(
        matches!(error, DemonstrationError::NoTelemetry { index: 0, .. }),
        "{error}"
    );
    assert!(error.to_string().contains("--telemetry"), "{error}");
    assert!(memory.is_empty(), "nothing half-loaded");
}
