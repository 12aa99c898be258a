//! Demonstrations: recorded drives (a sequence folder of frames, each with its telemetry and,
//! where known, the action chosen then) replayed through the racing envs' observation
//! pipeline and progress reward into the replay memory before training starts.
//!
//! A recorded step becomes the transition the env would have produced: x_k is frame k through
//! the observer (the reset on frame 0) with the action buffer, a_k the action recorded with
//! frame k — or, when a person drove and only the telemetry knows the inputs, the inputs
//! (gas, brake, steer) the feed reported with frame k + 1, held while that frame was captured
//! — and r_k the progress reward of frame k + 1's position. The drive ends at the finish (or
//! the reward rule's end) or at the last frame.

use std::path::Path;

use capture::Sequence;
use capture::sequence::SequenceError;
use reward::{ProgressReward, ReferencePath, Telemetry};

use super::memory::{ReplayMemory, Transition};
use env::observation::{ActionBuffer, ObservationBuilder};
use env::sim::RacingSettings;
use env::{DriveSummary, EnvError, Observation};

#[derive(Debug, thiserror::Error)]
pub enum DemonstrationError {
    #[error(transparent)]
    Sequence(#[from] SequenceError),
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error(
        "demonstration {dir}: frame {index} has no telemetry (record drives with \
         `rtrl capture --telemetry ADDR` or `rtrl record --sim --frames DIR`)"
    )]
    NoTelemetry { dir: String, index: usize },
    #[error("demonstration {dir}: {frames} frame(s), a demonstration needs at least two")]
    TooShort { dir: String, frames: usize },
}

/// Replays the sequence in `dir` into `memory` as transitions of a racing env with `settings`
/// rewarded along `path`.
pub fn prefill(
    memory: &mut ReplayMemory,
    dir: &Path,
    settings: &RacingSettings,
    path: &ReferencePath,
) -> Result<DriveSummary, DemonstrationError> {
    let sequence = Sequence::open(dir)?;
    let name = dir.display().to_string();
    let records = sequence.records().to_vec();
    if records.len() < 2 {
        return Err(DemonstrationError::TooShort {
            dir: name,
            frames: records.len(),
        });
    }
    let telemetry = |index: usize| {
        records[index]
            .telemetry
            .map(Telemetry::from_array)
            .ok_or(DemonstrationError::NoTelemetry {
                dir: name.clone(),
                index,
            })
    };
    let meta = sequence.meta();
    let mut observer = ObservationBuilder::new(
        settings.pipeline,
        &settings.lidar,
        &settings.images,
        meta.width as usize,
        meta.height as usize,
    )?;
    let mut reward = ProgressReward::new(path, settings.reward.clone());
    let mut actions = ActionBuffer::new(settings.timing.act_buf_len, 3);
    actions.reset(&[0.0; 3]);
    let with_buffer = |mut observation: Observation, actions: &ActionBuffer| {
        actions.append_to(&mut observation);
        observation
    };
    let mut observation = with_buffer(
        observer.reset(&sequence.frame(0)?, &telemetry(0)?)?,
        &actions,
    );
    let mut summary = DriveSummary::default();
    for k in 0..records.len() - 1 {
        let next_telemetry = telemetry(k + 1)?;
        let action = records[k].action.unwrap_or([
            next_telemetry.gas,
            next_telemetry.brake,
            next_telemetry.steer,
        ]);
        let next = observer.observe(&sequence.frame(k + 1)?, &next_telemetry)?;
        actions.push(&action);
        let next = with_buffer(next, &actions);
        let step = reward.step(next_telemetry.position(), next_telemetry.is_finished());
        let terminal = step.end.is_some();
        memory.push(&Transition {
            observation: &observation,
            action: &action,
            reward: step.total,
            next_observation: &next,
            terminal,
            end: terminal || k + 2 == records.len(),
            delays: None,
        });
        summary.steps += 1;
        summary.episode_return += step.total;
        summary.finished = step.end == Some(reward::EpisodeEnd::Finished);
        if terminal {
            break;
        }
        observation = next;
    }
    Ok(summary)
}
