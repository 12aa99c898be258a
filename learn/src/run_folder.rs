//! The run folder, in one place: every file a training run writes, its format, and the
//! metadata keys of its tensor files. `rtrl train`, `rtrl trainer`, `rtrl train --live`,
//! `rtrl run` and `rtrl plot` all read and write runs through this module, with or without
//! libtorch.
//!
//! ```text
//! runs/sac-classic-seed0/
//!   config.toml           the run's effective config (written once the run can start)
//!   episodes.jsonl        one EpisodeReport per line: training episodes and evaluations
//!   updates.jsonl         one UpdateStats per line: the mean of `report_every` updates
//!   best_lap.json         BestLap: the fastest evaluation lap and the car's line
//!   summary.json          LapSummary: the final evaluation of the saved policy
//!   live.json             live runs: the loop's timing and what the worker drove
//!   events.out.tfevents.* TensorBoard scalars (one file per session): tensorboard --logdir runs
//!   policy.safetensors    the best evaluation's actor (metadata: rtrl.policy, rtrl.config)
//!   checkpoint/           the latest actor, learner (rtrl.learner) and replay memory, each
//!                         with rtrl.counters: one set, written whole into checkpoint.next/
//!                         and then renamed into place (the set it replaces goes to
//!                         checkpoint.previous/ until then), so a crash leaves a whole set
//! ```

use std::fmt;

use atomic_write_file::AtomicWriteFile;
use std::fs::{self, File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use env::{LoopReport, ObserveReport};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use tracks::{Autopilot, CarParams, World};

use crate::config::Algorithm;
use crate::episode::{EpisodeReport, Evaluation, EvaluationSummary, Score};
use crate::tensorboard::EventFile;

pub use policy::POLICY_KEY;

/// The run's effective config; its presence marks a folder as a run.
pub const CONFIG_FILE: &str = "config.toml";
pub const EPISODES_FILE: &str = "episodes.jsonl";
pub const UPDATES_FILE: &str = "updates.jsonl";
pub const BEST_LAP_FILE: &str = "best_lap.json";
pub const SUMMARY_FILE: &str = "summary.json";
pub const LIVE_FILE: &str = "live.json";
/// The best evaluated actor: what `rtrl run --policy RUN` drives.
pub const POLICY_FILE: &str = "policy.safetensors";
/// The checkpoint: the latest actor, learner and memory.
pub const CHECKPOINT_DIR: &str = "checkpoint";
/// Where the next checkpoint set is written whole before it is renamed to `checkpoint/`, and
/// where the set it replaces waits meanwhile.
pub const NEXT_CHECKPOINT_DIR: &str = "checkpoint.next";
pub const PREVIOUS_CHECKPOINT_DIR: &str = "checkpoint.previous";
pub const LATEST_POLICY_FILE: &str = "checkpoint/policy.safetensors";
pub const LEARNER_FILE: &str = "checkpoint/learner.safetensors";
pub const MEMORY_FILE: &str = "checkpoint/memory.safetensors";
/// Metadata of every tensor file: the run's config (TOML).
pub const CONFIG_KEY: &str = "rtrl.config";
/// Metadata of checkpoint files: the progress counters (JSON).
pub const COUNTERS_KEY: &str = "rtrl.counters";
/// Metadata of the learner file: its `[learner]` config (JSON).
pub const LEARNER_KEY: &str = "rtrl.learner";

/// What reading or writing a run folder fails with.
#[derive(Debug, thiserror::Error)]
pub enum RunFolderError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path} line {line} does not parse: {reason}")]
    Parse {
        path: PathBuf,
        line: usize,
        reason: String,
    },
    #[error("{0} already holds a run: continue it with --resume, or choose another --out")]
    Taken(PathBuf),
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> RunFolderError + '_ {
    move |source| RunFolderError::Io {
        path: path.into(),
        source,
    }
}

/// Writes `contents` to `path` atomically: a hidden temporary file beside it (`.NAME.XXXXXX`)
/// is written, synced and renamed over `path`, and on Unix the folder is synced too, so a
/// crash leaves either the old file or the new one (and at worst a temporary file that names
/// what it was for). Works on Windows, where a folder cannot be opened to sync it.
pub fn write_atomically(path: &Path, contents: &[u8]) -> Result<(), RunFolderError> {
    write_with(AtomicWriteFile::options(), path, contents)
}

/// [`write_atomically`] for keys and tokens: on Unix the file is the owner's alone (0600) from
/// the moment its temporary file is created, never readable by others in between.
pub fn write_private(path: &Path, contents: &[u8]) -> Result<(), RunFolderError> {
    #[cfg(unix)]
    let options = {
        use atomic_write_file::unix::OpenOptionsExt as _;
        use std::os::unix::fs::OpenOptionsExt as _;
        let mut options = AtomicWriteFile::options();
        options.preserve_mode(false).mode(0o600);
        options
    };
    #[cfg(not(unix))]
    let options = AtomicWriteFile::options();
    write_with(options, path, contents)
}

fn write_with(
    options: atomic_write_file::OpenOptions,
    path: &Path,
    contents: &[u8],
) -> Result<(), RunFolderError> {
    let io = |source| RunFolderError::Io {
        path: path.into(),
        source,
    };
    if let Some(folder) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        fs::create_dir_all(folder).map_err(io)?;
    }
    let mut file = options.open(path).map_err(io)?;
    file.write_all(contents).map_err(io)?;
    file.commit().map_err(io)
}

/// Renames `from` to `to` (a file or a folder) and, on Unix, syncs the folder that holds them,
/// so that the rename outlives a crash.
pub fn rename_synced(from: &Path, to: &Path) -> Result<(), RunFolderError> {
    let io = |source| RunFolderError::Io {
        path: from.into(),
        source,
    };
    fs::rename(from, to).map_err(io)?;
    #[cfg(unix)]
    if let Some(folder) = to.parent().filter(|p| !p.as_os_str().is_empty()) {
        fs::File::open(folder)
            .and_then(|f| f.sync_all())
            .map_err(io)?;
    }
    Ok(())
}

/// Removes the folder `path` and what it holds, if it exists.
pub fn remove_folder(path: &Path) -> Result<(), RunFolderError> {
    match fs::remove_dir_all(path) {
        Err(source) if source.kind() != std::io::ErrorKind::NotFound => Err(RunFolderError::Io {
            path: path.into(),
            source,
        }),
        _ => Ok(()),
    }
}

/// `value` as pretty JSON in `path`, atomically.
pub fn write_json(path: &Path, value: &impl Serialize) -> Result<(), RunFolderError> {
    let text = serde_json::to_string_pretty(value).expect("plain data");
    write_atomically(path, text.as_bytes())
}

/// `ALGORITHM-WORLD[-delayed]-seedSEED`: the name of a new run's folder under `runs/`.
pub fn run_name(algorithm: Algorithm, world: &str, delayed: bool, seed: u64) -> String {
    let delayed = if delayed { "-delayed" } else { "" };
    format!(
        "{}-{world}{delayed}-seed{seed}",
        algorithm.name().to_lowercase()
    )
}

/// `out` if it holds no run yet, or `runs/NAME` with `-2`, `-3`… when taken.
pub fn new_run_folder(out: Option<&Path>, name: &str) -> Result<PathBuf, RunFolderError> {
    if let Some(out) = out {
        if out.join(CONFIG_FILE).exists() {
            return Err(RunFolderError::Taken(out.into()));
        }
        return Ok(out.into());
    }
    let base = format!("runs/{name}");
    let mut dir = PathBuf::from(&base);
    let mut k = 2;
    while dir.exists() {
        dir = PathBuf::from(format!("{base}-{k}"));
        k += 1;
    }
    Ok(dir)
}

/// The mean of the updates since the last report, with the rates since then: a line of
/// `updates.jsonl`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateStats {
    pub updates: u64,
    pub env_steps: u64,
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub alpha: f64,
    pub entropy: f64,
    pub updates_per_second: f64,
    pub env_steps_per_second: f64,
    pub wall_seconds: f64,
}

/// What a training loop tells its caller, and what the run folder records.
pub enum TrainEvent<'a> {
    Episode(&'a EpisodeReport),
    Evaluation(&'a [Evaluation]),
    Updates(&'a UpdateStats),
    Checkpoint(&'a Path),
    /// A better evaluation: its actor is now the run's policy file.
    BestPolicy(&'a Score),
}

/// A live run's `live.json`: how the loop kept time, how long observing took, and what the
/// worker drove (its report, `W`).
#[derive(Debug, Serialize)]
pub struct LiveRun<W: Serialize> {
    pub live_loop: LoopReport,
    pub worker: W,
    #[serde(flatten)]
    pub observe: ObserveReport,
}

/// The fastest evaluation lap of a run (`best_lap.json`): its time and the car's
/// ground-plane line.
#[derive(Debug, Serialize, Deserialize)]
pub struct BestLap {
    pub lap_time: f64,
    pub env_steps: u64,
    /// `[x, z]` world metres, one per step.
    pub positions: Vec<[f64; 2]>,
}

/// Laps driven by a fixed policy (`summary.json`, and what `rtrl run` prints).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LapSummary {
    pub track: String,
    pub laps: usize,
    /// Mean return of the episodes.
    pub mean_return: f64,
    pub finished: usize,
    /// Mean lap time of the finished laps, seconds.
    pub mean_lap_time: Option<f64>,
    pub best_lap_time: Option<f64>,
    /// The track's limit lap time (grip-limited speed profile), seconds: synthetic tracks.
    pub limit_lap_time: Option<f64>,
    /// mean_lap_time / limit_lap_time.
    pub limit_ratio: Option<f64>,
    /// Seconds of training until the first finished episode (training runs only).
    pub first_finish_seconds: Option<f64>,
    pub env_steps: u64,
    pub updates: u64,
    pub wall_seconds: f64,
    /// The live loop's timing (live runs only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub live_loop: Option<LoopReport>,
}

impl LapSummary {
    /// The laps of `reports` on `track`, against the track's limit lap where it has one
    /// ([`limit_lap_time`]: a synthetic track's).
    pub fn new(track: &str, limit_lap_time: Option<f64>, reports: &[EpisodeReport]) -> Self {
        let laps: Vec<f64> = reports
            .iter()
            .filter_map(|r| r.lap_time.filter(|_| r.finished))
            .collect();
        let mean = (!laps.is_empty()).then(|| laps.iter().sum::<f64>() / laps.len() as f64);
        Self {
            track: track.into(),
            laps: reports.len(),
            mean_return: reports.iter().map(|r| r.episode_return).sum::<f64>()
                / reports.len().max(1) as f64,
            finished: laps.len(),
            mean_lap_time: mean,
            best_lap_time: laps.iter().copied().reduce(f64::min),
            limit_lap_time,
            limit_ratio: mean.zip(limit_lap_time).map(|(m, limit)| m / limit),
            ..Self::default()
        }
    }
}

impl fmt::Display for LapSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let Some(mean) = self.mean_lap_time else {
            return write!(
                f,
                "{} episodes of {}, mean return {:.1}, none finished",
                self.laps, self.track, self.mean_return
            );
        };
        write!(
            f,
            "{}/{} laps of {} finished, mean {mean:.2} s, best {:.2} s",
            self.finished,
            self.laps,
            self.track,
            self.best_lap_time.unwrap_or(mean)
        )?;
        if let Some((ratio, limit)) = self.limit_ratio.zip(self.limit_lap_time) {
            write!(f, "; mean = {ratio:.3} × the limit lap ({limit:.2} s)")?;
        }
        Ok(())
    }
}

/// The grip-limited lap time of a synthetic track (`rtrl sim --info`); none for a game map.
pub fn limit_lap_time(track: &str) -> Option<f64> {
    let track = Arc::new(tracks::find(track).ok()?);
    Some(
        Autopilot::new(&World::new(track, CarParams::default()))
            .profile()
            .lap_time,
    )
}

/// Every line of a JSON-lines report of the run (`episodes.jsonl`, `updates.jsonl`).
pub fn read_jsonl<T: DeserializeOwned>(path: &Path) -> Result<Vec<T>, RunFolderError> {
    let text = fs::read_to_string(path).map_err(io_error(path))?;
    text.lines()
        .enumerate()
        .filter(|(_, line)| !line.trim().is_empty())
        .map(|(k, line)| {
            serde_json::from_str(line).map_err(|e| RunFolderError::Parse {
                path: path.into(),
                line: k + 1,
                reason: e.to_string(),
            })
        })
        .collect()
}

/// The run's best lap, if it finished one.
pub fn read_best_lap(dir: &Path) -> Result<Option<BestLap>, RunFolderError> {
    let path = dir.join(BEST_LAP_FILE);
    let Ok(text) = fs::read_to_string(&path) else {
        return Ok(None);
    };
    serde_json::from_str(&text)
        .map(Some)
        .map_err(|e| RunFolderError::Parse {
            path,
            line: 1,
            reason: e.to_string(),
        })
}

fn append(path: &Path) -> Result<BufWriter<File>, RunFolderError> {
    let file = OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(io_error(path))?;
    Ok(BufWriter::new(file))
}

/// Rewrites the JSON-lines report at `path` (if any) without its lines past `env_steps`.
fn drop_lines_past(path: &Path, env_steps: u64) -> Result<(), RunFolderError> {
    let Ok(text) = fs::read_to_string(path) else {
        return Ok(());
    };
    let past = |line: &str| {
        serde_json::from_str::<serde_json::Value>(line)
            .ok()
            .and_then(|value| value["env_steps"].as_u64())
            .is_some_and(|steps| steps > env_steps)
    };
    let kept: Vec<&str> = text.lines().filter(|line| !past(line)).collect();
    if kept.len() == text.lines().count() {
        return Ok(());
    }
    tracing::info!(
        dropped = text.lines().count() - kept.len(),
        file = %path.display(),
        "resumed at env step {env_steps}: dropped the report lines after it (written again)"
    );
    let mut rewritten = kept.join("\n");
    if !rewritten.is_empty() {
        rewritten.push('\n');
    }
    write_atomically(path, rewritten.as_bytes())
}

/// The writer of a run's reports: `episodes.jsonl`, `updates.jsonl`, `best_lap.json` and the
/// TensorBoard scalars, appended to when a run is resumed.
pub struct RunLog {
    dir: PathBuf,
    episodes: BufWriter<File>,
    updates: BufWriter<File>,
    events: EventFile,
    first_finish_seconds: Option<f64>,
    /// Finished training episodes (of every session).
    finished_laps: u64,
    best_lap: Option<f64>,
}

impl RunLog {
    /// The reports of the run in `dir`, whose learning stands at `env_steps` (0: a new run; a
    /// resumed run: its checkpoint's). Lines past it — written after the last checkpoint by a
    /// session that was then cut off, and about to be written again — are dropped first, so
    /// that a resumed run's reports hold each episode and update once.
    pub fn open(dir: &Path, env_steps: u64) -> Result<Self, RunFolderError> {
        fs::create_dir_all(dir).map_err(io_error(dir))?;
        for file in [EPISODES_FILE, UPDATES_FILE] {
            drop_lines_past(&dir.join(file), env_steps)?;
        }
        let best_lap = read_best_lap(dir).ok().flatten().map(|lap| lap.lap_time);
        // A resumed run keeps its first finish and its count of laps.
        let finished: Vec<f64> = read_jsonl::<EpisodeReport>(&dir.join(EPISODES_FILE))
            .unwrap_or_default()
            .into_iter()
            .filter(|report| report.finished && !report.evaluation)
            .map(|report| report.wall_seconds)
            .collect();
        Ok(Self {
            episodes: append(&dir.join(EPISODES_FILE))?,
            updates: append(&dir.join(UPDATES_FILE))?,
            events: EventFile::create(dir).map_err(io_error(dir))?,
            dir: dir.into(),
            first_finish_seconds: finished.first().copied(),
            finished_laps: finished.len() as u64,
            best_lap,
        })
    }

    /// Seconds of training until the first finished training episode.
    pub fn first_finish_seconds(&self) -> Option<f64> {
        self.first_finish_seconds
    }

    /// The fastest finished evaluation lap so far, seconds.
    pub fn best_lap(&self) -> Option<f64> {
        self.best_lap
    }

    pub fn record(&mut self, event: &TrainEvent<'_>) -> Result<(), RunFolderError> {
        let episodes_path = self.dir.join(EPISODES_FILE);
        let updates_path = self.dir.join(UPDATES_FILE);
        match event {
            TrainEvent::Episode(report) => {
                self.write_line(&episodes_path, report, true)?;
                if report.finished {
                    self.finished_laps += 1;
                    self.first_finish_seconds.get_or_insert(report.wall_seconds);
                }
            }
            TrainEvent::Evaluation(evaluations) => {
                for evaluation in evaluations.iter() {
                    self.write_line(&episodes_path, &evaluation.report, true)?;
                }
                self.keep_best_lap(evaluations)?;
            }
            TrainEvent::Updates(stats) => self.write_line(&updates_path, stats, false)?,
            TrainEvent::Checkpoint(_) => {
                self.episodes.flush().map_err(io_error(&episodes_path))?;
                self.updates.flush().map_err(io_error(&updates_path))?;
            }
            TrainEvent::BestPolicy(_) => {}
        }
        self.write_scalars(event)
            .map_err(io_error(self.events.path()))
    }

    /// The event's TensorBoard scalars, at its env step; flushed with every episode and
    /// evaluation, so a dashboard is at most an episode behind.
    fn write_scalars(&mut self, event: &TrainEvent<'_>) -> std::io::Result<()> {
        let events = &mut self.events;
        match event {
            TrainEvent::Episode(report) => {
                events.scalar("train/return", report.episode_return);
                events.scalar("train/episode_steps", report.length as f64);
                events.scalar("train/finished_laps", self.finished_laps as f64);
                if let Some(lap) = report.lap_time.filter(|_| report.finished) {
                    events.scalar("train/lap_time", lap);
                }
                loop_scalars(events, report);
                events.end_step(report.env_steps)?;
                events.flush()
            }
            TrainEvent::Evaluation(evaluations) => {
                let Some(first) = evaluations.first() else {
                    return Ok(());
                };
                let summary = EvaluationSummary::of(evaluations);
                events.scalar("eval/return", summary.mean_return);
                events.scalar("eval/finished_fraction", summary.finished_fraction);
                if let Some(lap) = summary.mean_finished_lap {
                    events.scalar("eval/lap_time", lap);
                }
                // A live worker's evaluation episode is driven by the same loop.
                loop_scalars(events, &first.report);
                events.end_step(first.report.env_steps)?;
                events.flush()
            }
            TrainEvent::Updates(stats) => {
                events.scalar("loss/critic", stats.critic_loss);
                events.scalar("loss/actor", stats.actor_loss);
                events.scalar("policy/alpha", stats.alpha);
                events.scalar("policy/entropy", stats.entropy);
                events.scalar("speed/updates_per_second", stats.updates_per_second);
                events.scalar("speed/env_steps_per_second", stats.env_steps_per_second);
                events.end_step(stats.env_steps)
            }
            TrainEvent::Checkpoint(_) => events.flush(),
            TrainEvent::BestPolicy(_) => Ok(()),
        }
    }

    /// One JSON line into `episodes.jsonl` (`episodes`) or `updates.jsonl`; episodes are
    /// flushed at once, updates at the next checkpoint.
    fn write_line(
        &mut self,
        path: &Path,
        value: &impl Serialize,
        episodes: bool,
    ) -> Result<(), RunFolderError> {
        let line = serde_json::to_string(value).expect("plain data");
        let writer = if episodes {
            &mut self.episodes
        } else {
            &mut self.updates
        };
        writeln!(writer, "{line}").map_err(io_error(path))?;
        if episodes {
            writer.flush().map_err(io_error(path))?;
        }
        Ok(())
    }

    /// Keeps the fastest finished evaluation lap's line for `rtrl plot`.
    fn keep_best_lap(&mut self, evaluations: &[Evaluation]) -> Result<(), RunFolderError> {
        for evaluation in evaluations {
            let r = &evaluation.report;
            let Some(lap) = r.lap_time.filter(|_| r.finished) else {
                continue;
            };
            if self.best_lap.is_none_or(|best| lap < best) {
                self.best_lap = Some(lap);
                let best = BestLap {
                    lap_time: lap,
                    env_steps: r.env_steps,
                    positions: evaluation.positions.iter().map(|p| [p[0], p[2]]).collect(),
                };
                write_json(&self.dir.join(BEST_LAP_FILE), &best)?;
            }
        }
        Ok(())
    }
}

/// A live loop's figures at an episode's end, where it has them.
fn loop_scalars(events: &mut EventFile, report: &EpisodeReport) {
    if let Some(live) = &report.live_loop {
        events.scalar("loop/mean_period_ms", live.mean_period_ms);
        events.scalar("loop/start_jitter_p99_ms", live.jitter_p99_ms);
        events.scalar("loop/observation_age_p50_ms", live.observation_age_p50_ms);
        events.scalar("loop/observation_age_p99_ms", live.observation_age_p99_ms);
        events.scalar("loop/timeouts", live.timeouts as f64);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(unix)]
    #[test]
    fn private_files_are_the_owners_alone_even_over_a_readable_one() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let token = dir.path().join("token");
        std::fs::write(&token, "old\n").unwrap();
        std::fs::set_permissions(&token, fs::Permissions::from_mode(0o644)).unwrap();
        write_private(&token, b"secret\n").unwrap();
        let mode = fs::metadata(&token).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600, "{mode:o}");
        assert_eq!(fs::read_to_string(&token).unwrap(), "secret\n");
    }

    fn episode(episode: u64, finished: bool, lap_time: Option<f64>) -> EpisodeReport {
        EpisodeReport {
            episode,
            env_steps: 100 * (episode + 1),
            episode_return: 1.5,
            length: 100,
            finished,
            lap_time,
            wall_seconds: 10.0 * (episode + 1) as f64,
            ..EpisodeReport::default()
        }
    }

    #[test]
    fn a_run_log_reopened_keeps_its_first_finish_and_best_lap() {
        let dir = tempfile::tempdir().unwrap();
        let mut log = RunLog::open(dir.path(), 0).unwrap();
        log.record(&TrainEvent::Episode(&episode(0, false, None)))
            .unwrap();
        log.record(&TrainEvent::Episode(&episode(1, true, Some(30.0))))
            .unwrap();
        let evaluation = Evaluation {
            report: episode(2, true, Some(28.5)),
            positions: vec![[1.0, 0.0, 2.0], [3.0, 0.0, 4.0]],
        };
        log.record(&TrainEvent::Evaluation(std::slice::from_ref(&evaluation)))
            .unwrap();
        drop(log);

        let reopened = RunLog::open(dir.path(), 1000).unwrap();
        assert_eq!(reopened.first_finish_seconds(), Some(20.0));
        assert_eq!(reopened.best_lap(), Some(28.5));
        let best = read_best_lap(dir.path()).unwrap().unwrap();
        assert_eq!(best.positions, vec![[1.0, 2.0], [3.0, 4.0]]);
        let lines: Vec<EpisodeReport> = read_jsonl(&dir.path().join(EPISODES_FILE)).unwrap();
        assert_eq!(lines.len(), 3);
    }

    #[test]
    fn a_run_log_reopened_at_its_checkpoint_drops_the_lines_written_after_it() {
        let dir = tempfile::tempdir().unwrap();
        let mut log = RunLog::open(dir.path(), 0).unwrap();
        for k in 0..5 {
            log.record(&TrainEvent::Episode(&episode(k, k == 3, Some(30.0))))
                .unwrap();
        }
        drop(log);
        // Checkpointed at 200 steps (episodes 0 and 1), killed at 500.
        let resumed = RunLog::open(dir.path(), 200).unwrap();
        let lines: Vec<EpisodeReport> = read_jsonl(&dir.path().join(EPISODES_FILE)).unwrap();
        assert_eq!(lines.iter().map(|e| e.episode).collect::<Vec<_>>(), [0, 1]);
        assert_eq!(
            resumed.first_finish_seconds(),
            None,
            "episode 3's finish is gone"
        );
    }

    #[test]
    fn a_corrupt_report_line_is_named_by_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(EPISODES_FILE);
        fs::write(&path, "{\"episode\": 0}\nnot json\n").unwrap();
        let error = read_jsonl::<serde_json::Value>(&path)
            .unwrap_err()
            .to_string();
        assert!(error.contains("episodes.jsonl line 2"), "{error}");
    }

    #[test]
    fn a_folder_holding_a_run_is_not_taken_again() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(new_run_folder(Some(dir.path()), "x").unwrap(), dir.path());
        write_atomically(&dir.path().join(CONFIG_FILE), b"seed = 0\n").unwrap();
        let error = new_run_folder(Some(dir.path()), "x").unwrap_err();
        assert!(matches!(error, RunFolderError::Taken(_)), "{error}");
    }

    #[test]
    fn run_names_say_algorithm_world_delays_and_seed() {
        assert_eq!(
            run_name(Algorithm::Dcac, "oval", true, 3),
            "dcac-oval-delayed-seed3"
        );
    }
}
