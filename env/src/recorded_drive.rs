//! Recording a drive: the synthetic world's autopilot drives one episode, and every frame
//! is written into a sequence folder with its telemetry and the action chosen from it — what
//! `rtrl record --sim --frames` writes and `[train] demonstrations` replays into the memory.

use std::path::Path;
use std::sync::Arc;

use capture::sequence::SequenceError;
use capture::{Frame, SequenceWriter};
use tracks::Autopilot;
use tracks::render::Renderer;

use crate::sim::{RacingSettings, SimConfig, SimEnv};
use crate::{Env, EnvError};

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error(transparent)]
    Sequence(#[from] SequenceError),
    #[error(transparent)]
    Env(#[from] EnvError),
}

/// What a recorded drive held.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DriveSummary {
    pub steps: usize,
    pub episode_return: f64,
    pub finished: bool,
}

/// Drives the synthetic world with its autopilot for one episode (to the finish, or until
/// the env ends it) and records it into a new sequence folder `out`: every frame at the env's
/// size, its telemetry, and the action the autopilot chose from it.
pub fn record_autopilot(
    config: &SimConfig,
    settings: &RacingSettings,
    seed: u64,
    out: &Path,
) -> Result<DriveSummary, RecordError> {
    let mut env = SimEnv::new(config, settings, seed)?;
    let track = Arc::new(tracks::find(&config.track).map_err(EnvError::from)?);
    let renderer = Renderer::standard(&track, config.width, config.height);
    let pilot = Autopilot::new(env.world());
    let mut writer = SequenceWriter::create(
        out,
        &format!(
            "rtrl autopilot in the synthetic world, track {}",
            config.track
        ),
    )?;
    let mut rgba = vec![0; 4 * config.width * config.height];
    let mut frame = |env: &SimEnv| {
        renderer.render(env.world().pose(), &mut rgba);
        let (width, height) = (config.width as u32, config.height as u32);
        Frame::from_rgba(width, height, rgba.clone(), std::time::Instant::now())
            .map_err(SequenceError::from)
    };
    env.reset(Some(seed))?;
    let mut summary = DriveSummary::default();
    loop {
        let action = pilot.act(env.world()).to_array();
        let telemetry = env.world().telemetry().to_array();
        writer.push(&frame(&env)?, Some(telemetry), Some(action))?;
        let step = env.step(&action)?;
        summary.steps += 1;
        summary.episode_return += step.reward;
        summary.finished = step.info.end == Some(reward::EpisodeEnd::Finished);
        if step.done() {
            let telemetry = env.world().telemetry().to_array();
            writer.push(&frame(&env)?, Some(telemetry), None)?;
            break;
        }
    }
    writer.finish()?;
    Ok(summary)
}
