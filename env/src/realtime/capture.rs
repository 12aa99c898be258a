//! The capture thread: observations captured at a step's offset (step mode) or in a stream
//! of their own timed to finish just before each step ends (continuous mode), and
//! [`CaptureThread`], everything the loop keeps about it.

use std::sync::Arc;
use std::sync::mpsc::{self, Receiver, Sender, TryRecvError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::timing::{RunningStats, sleep_plainly_until, sleep_until};
use super::{Observed, RealTimeInterface};
use crate::EnvError;

/// What the capture thread is told.
enum CaptureCommand {
    /// Capture once at this instant (step mode).
    Once(Instant),
    /// Capture once every `period` (continuous mode), each timed to be done just before a
    /// step's end — the control clock's ends are `end`, `end + period`, … — until halted or
    /// until an observation ends the episode or fails. The first capture is at `first`.
    Stream {
        first: Instant,
        end: Instant,
        period: Duration,
    },
    /// Stop streaming; answered with [`CaptureReport::Halted`] once no capture is under way.
    Halt,
}

enum CaptureReport {
    Captured(Capture),
    Halted,
}

/// One observation, stamped.
struct Capture {
    observed: Result<Observed, EnvError>,
    captured: Instant,
    /// How long `observe` took.
    observe: Duration,
}

/// What a continuous capture leaves between its expected end and the step's end: it waits with
/// a plain sleep (which overshoots by up to a millisecond on a busy machine), never spinning
/// beside the control thread's spin at the step end.
const STREAM_MARGIN: Duration = Duration::from_micros(1500);

/// Continuous capture's schedule: captures timed to finish just before the control steps end.
struct Stream {
    /// The next capture.
    at: Instant,
    /// The next step end a capture is aimed at.
    end: Instant,
    period: Duration,
    /// How long an observation takes: running mean and mean absolute deviation, seconds.
    observe_mean: f64,
    observe_deviation: f64,
}

impl Stream {
    /// After a capture that took `took`, finished at `now`: the next, started early enough
    /// (mean + 3 deviations + [`STREAM_MARGIN`]) to be done before the next step end it can
    /// make, or at once when captures are slower than steps.
    fn schedule_next(&mut self, took: Duration, now: Instant) {
        const SMOOTHING: f64 = 0.1;
        let took = took.as_secs_f64();
        self.observe_deviation +=
            SMOOTHING * ((took - self.observe_mean).abs() - self.observe_deviation);
        self.observe_mean += SMOOTHING * (took - self.observe_mean);
        let lead = Duration::from_secs_f64(self.observe_mean + 3.0 * self.observe_deviation)
            + STREAM_MARGIN;
        if lead >= self.period {
            self.at = now;
            return;
        }
        while self.end <= now + lead {
            self.end += self.period;
        }
        self.at = self.end - lead;
    }
}

/// The capture thread: waits for commands, captures when told.
fn capture_loop<I: RealTimeInterface>(
    interface: &I,
    commands: Receiver<CaptureCommand>,
    reports: Sender<CaptureReport>,
) {
    let mut stream: Option<Stream> = None;
    loop {
        let command = if stream.is_some() {
            match commands.try_recv() {
                Ok(command) => Some(command),
                Err(TryRecvError::Empty) => None,
                Err(TryRecvError::Disconnected) => return,
            }
        } else {
            match commands.recv() {
                Ok(command) => Some(command),
                Err(_) => return,
            }
        };
        match command {
            Some(CaptureCommand::Once(at)) => {
                stream = None;
                sleep_until(at);
            }
            Some(CaptureCommand::Stream { first, end, period }) => {
                // The observe figures carry over a re-anchoring of the same stream.
                let (observe_mean, observe_deviation) = stream
                    .as_ref()
                    .map_or((0.0, 0.0), |s| (s.observe_mean, s.observe_deviation));
                stream = Some(Stream {
                    at: first,
                    end,
                    period,
                    observe_mean,
                    observe_deviation,
                });
                sleep_plainly_until(first);
            }
            Some(CaptureCommand::Halt) => {
                stream = None;
                if reports.send(CaptureReport::Halted).is_err() {
                    return;
                }
                continue;
            }
            None => sleep_plainly_until(stream.as_ref().expect("streaming").at),
        }
        let captured = Instant::now();
        let observed = interface.observe();
        let observe = captured.elapsed();
        let episode_over = observed.as_ref().map_or(true, |o| o.terminated);
        if let Some(schedule) = &mut stream {
            schedule.schedule_next(observe, Instant::now());
            if episode_over {
                stream = None;
            }
        }
        let report = Capture {
            observed,
            captured,
            observe,
        };
        if reports.send(CaptureReport::Captured(report)).is_err() {
            return;
        }
    }
}

/// The observation a step returns, with what it earned since the previous step's.
pub(super) struct Newest {
    pub(super) observed: Observed,
    pub(super) captured: Instant,
}

/// The capture thread and what the loop keeps about it: its channels, whether a stream runs,
/// whether the stream must aim at a restarted clock, and (continuous mode) the last
/// observation, returned again when nothing newer arrived.
pub(super) struct CaptureThread {
    commands: Option<Sender<CaptureCommand>>,
    reports: Receiver<CaptureReport>,
    worker: Option<JoinHandle<()>>,
    streaming: bool,
    reanchor: bool,
    last: Option<Newest>,
}

impl CaptureThread {
    pub(super) fn start<I: RealTimeInterface>(interface: Arc<I>) -> Result<Self, EnvError> {
        let (commands, inbox) = mpsc::channel();
        let (outbox, reports) = mpsc::channel();
        let worker = std::thread::Builder::new()
            .name("rtrl-capture".into())
            .spawn(move || capture_loop(&*interface, inbox, outbox))
            .map_err(|e| EnvError::Worker(format!("cannot start the worker thread: {e}")))?;
        Ok(Self {
            commands: Some(commands),
            reports,
            worker: Some(worker),
            streaming: false,
            reanchor: false,
            last: None,
        })
    }

    fn command(&self, command: CaptureCommand) -> Result<(), EnvError> {
        self.commands
            .as_ref()
            .and_then(|commands| commands.send(command).ok())
            .ok_or_else(|| EnvError::Worker("it is gone".into()))
    }

    /// Step mode: one capture at `at`.
    pub(super) fn capture_at(&self, at: Instant) -> Result<(), EnvError> {
        self.command(CaptureCommand::Once(at))
    }

    /// Continuous mode: a stream from `first`, aimed at the step ends `end`, `end + period`,
    /// …, unless one runs already on the current clock.
    pub(super) fn keep_streaming(
        &mut self,
        first: Instant,
        end: Instant,
        period: Duration,
    ) -> Result<(), EnvError> {
        if self.streaming && !std::mem::take(&mut self.reanchor) {
            return Ok(());
        }
        self.command(CaptureCommand::Stream { first, end, period })?;
        self.streaming = true;
        Ok(())
    }

    /// The control clock restarted (a timeout): the stream aims at its new step ends from the
    /// next step on.
    pub(super) fn reanchor(&mut self) {
        self.reanchor = true;
    }

    fn receive(&mut self) -> Result<CaptureReport, EnvError> {
        self.reports
            .recv()
            .map_err(|_| EnvError::Worker("it panicked or stopped during a step".into()))
    }

    fn take(capture: Capture, observe: &mut RunningStats) -> Result<Newest, EnvError> {
        observe.push(capture.observe.as_secs_f64());
        Ok(Newest {
            observed: capture.observed?,
            captured: capture.captured,
        })
    }

    /// Step mode: the observation captured during the step that just ended.
    pub(super) fn captured(&mut self, observe: &mut RunningStats) -> Result<Newest, EnvError> {
        match self.receive()? {
            CaptureReport::Captured(capture) => Self::take(capture, observe),
            CaptureReport::Halted => Err(EnvError::Worker("halted in step mode".into())),
        }
    }

    /// Continuous mode: the newest observation arrived, with the rewards of those it
    /// supersedes (none is lost), or the last one again (reward 0) when none arrived.
    pub(super) fn newest(&mut self, observe: &mut RunningStats) -> Result<Newest, EnvError> {
        let mut newest: Option<Newest> = None;
        loop {
            let capture = match self.reports.try_recv() {
                Ok(CaptureReport::Captured(capture)) => capture,
                Ok(CaptureReport::Halted) => continue,
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => {
                    return Err(EnvError::Worker("it panicked or stopped".into()));
                }
            };
            let mut arrived = Self::take(capture, observe)?;
            if let Some(older) = newest {
                arrived.observed.reward += older.observed.reward;
            }
            let over = arrived.observed.terminated;
            newest = Some(arrived);
            if over {
                break;
            }
        }
        let newest = match (newest, self.last.take()) {
            (Some(newest), _) => newest,
            (None, Some(last)) => Newest {
                observed: Observed {
                    reward: 0.0,
                    ..last.observed
                },
                captured: last.captured,
            },
            (None, None) => return Err(EnvError::Worker("no observation arrived".into())),
        };
        self.remember(Newest {
            observed: newest.observed.clone(),
            captured: newest.captured,
        });
        Ok(newest)
    }

    /// Continuous mode: what is returned again when nothing newer arrives.
    pub(super) fn remember(&mut self, newest: Newest) {
        self.last = Some(newest);
    }

    /// Forgets the last observation (a new episode starts).
    pub(super) fn forget(&mut self) {
        self.last = None;
    }

    /// Step mode: drops the capture of a step abandoned by a reset.
    pub(super) fn drop_capture(&mut self) -> Result<(), EnvError> {
        self.receive().map(|_| ())
    }

    /// Continuous mode: stops the stream and drops what it captured since (the world is
    /// paused or restarted).
    pub(super) fn halt(&mut self) -> Result<(), EnvError> {
        if !std::mem::take(&mut self.streaming) {
            return Ok(());
        }
        self.command(CaptureCommand::Halt)?;
        while !matches!(self.receive()?, CaptureReport::Halted) {}
        Ok(())
    }
}

impl Drop for CaptureThread {
    fn drop(&mut self) {
        // Closing the channel ends the worker after the capture under way; the interface (and
        // the controller it holds, which lets go of every key) drops with the last Arc.
        self.commands = None;
        if let Some(worker) = self.worker.take() {
            let _ = worker.join();
        }
    }
}
