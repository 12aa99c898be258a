//! Samples on the wire rebuild exactly: a delayed image env (whose observations repeat and
//! skip) driven for several episodes, its transitions encoded as a worker does — every batch
//! decoded again and compared with them — and the trainer's replay memory filled from the
//! decoded batches equal to one filled with the transitions themselves.

use env::observation::Pipeline;
use env::sim::{RacingSettings, SimConfig, SimEnv};
use env::{DelayConfig, DelayLaw, DelayedEnv, Env};
use learn::{ReplayMemory, Transition};
use policy::InputShape;
use prost::Message;
use remote::samples::OwnedStep;
use remote::{SampleDecoder, SampleEncoder};

#[test]
fn delayed_image_samples_rebuild_into_the_same_memory() {
    let settings = RacingSettings {
        pipeline: Pipeline::Images,
        ..RacingSettings::default()
    };
    let delays = DelayConfig {
        action: DelayLaw::Uniform { low: 0, high: 2 },
        observation: DelayLaw::Uniform { low: 0, high: 2 },
        ..DelayConfig::default()
    };
    let sim = SimEnv::new(&SimConfig::default(), &settings, 5).unwrap();
    let mut env = DelayedEnv::new(sim, delays, 5).unwrap();
    let space = env.observation_space();
    let shape = space.images.expect("an image stack");
    let action_dim = env.action_space().dim;
    let input = InputShape::from(&space);
    let decoder = SampleDecoder::new(input, action_dim);
    let mut encoder = SampleEncoder::new("w", space.images, true);
    let mut direct = ReplayMemory::new(2_000, input, action_dim);
    let mut rebuilt = ReplayMemory::new(2_000, input, action_dim);
    let (mut steps, mut bytes) = (0, 0);
    for episode in 0..4 {
        let (mut observation, _) = env.reset(Some(episode)).unwrap();
        encoder.start(&observation).unwrap();
        for k in 0..150 {
            let action = vec![1.0, 0.0, ((k % 7) as f32 - 3.0) / 3.0];
            let step = env.step(&action).unwrap();
            let end = step.done() || k == 149;
            direct.push(&Transition {
                observation: &observation,
                action: &action,
                reward: step.reward,
                next_observation: &step.observation,
                terminal: step.terminated,
                end,
                delays: step.info.delays,
            });
            encoder
                .push(&OwnedStep {
                    action,
                    reward: step.reward,
                    terminal: step.terminated,
                    end,
                    delays: step.info.delays,
                    next: step.observation.clone(),
                })
                .unwrap();
            steps += 1;
            if end || encoder.steps() == 40 {
                // Fails if the batch does not rebuild into the transitions it was made of.
                let batch = encoder.take_batch(0, Some(&decoder)).unwrap().unwrap();
                bytes += batch.encoded_len();
                for run in decoder.decode(&batch).unwrap() {
                    run.push_into(&mut rebuilt);
                }
            }
            if end {
                break;
            }
            observation = step.observation;
        }
    }
    assert_eq!(direct.len(), steps);
    assert_eq!(rebuilt.len(), steps);
    let (direct, rebuilt) = (direct.state(), rebuilt.state());
    assert_eq!(direct.len(), rebuilt.len());
    for ((name, a), (other, b)) in direct.iter().zip(&rebuilt) {
        assert_eq!(name, other);
        assert!(a.equal(b), "{name} differs");
    }
    // One new frame a step at most, compressed: far less than the stack x′ itself.
    let per_step = bytes as f64 / steps as f64;
    assert!(
        per_step < (shape.len() / 4) as f64,
        "{per_step:.0} bytes a step for stacks of {} bytes",
        shape.len()
    );
}
