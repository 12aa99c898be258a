//! The progress bar of a training run and the lines it prints: when it will be done, the
//! latest return and evaluation, the best evaluation lap, updates per second, and the moments
//! worth a line (first finish, evaluations, a new best policy).

use indicatif::{ProgressBar, ProgressStyle};
use learn::{EvaluationSummary, RunLog, TrainEvent};

pub struct Progress {
    bar: ProgressBar,
    last_return: f64,
    last_evaluation: Option<EvaluationSummary>,
    updates_per_second: f64,
    /// The newest weights broadcast (remote trainer).
    weights_version: Option<u64>,
    first_finish_shown: bool,
    best_lap: Option<f64>,
}

impl Progress {
    /// The bar of a run of `steps` env steps whose reports `log` writes.
    pub fn new(steps: u64, log: &RunLog) -> Self {
        let bar = ProgressBar::new(steps).with_style(
            ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] {pos}/{len} steps, {eta} left  {msg}",
            )
            .expect("a valid template")
            .progress_chars("=> "),
        );
        Self {
            bar,
            last_return: 0.0,
            last_evaluation: None,
            updates_per_second: 0.0,
            weights_version: None,
            // A resumed run has shown its first finish already.
            first_finish_shown: log.first_finish_seconds().is_some(),
            best_lap: log.best_lap(),
        }
    }

    pub fn set_position(&self, env_steps: u64) {
        self.bar.set_position(env_steps);
    }

    pub fn println(&self, line: &str) {
        self.bar.suspend(|| println!("{line}"));
    }

    pub fn suspend(&self, f: impl FnOnce()) {
        self.bar.suspend(f);
    }

    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }

    /// The remote trainer broadcast `version`.
    pub fn published(&mut self, version: u64) {
        self.weights_version = Some(version);
        self.refresh();
    }

    /// Shows `event`, which `log` has recorded.
    pub fn show(&mut self, event: &TrainEvent<'_>, log: &RunLog) {
        match event {
            TrainEvent::Episode(report) => {
                self.last_return = report.episode_return;
                if report.finished && !report.evaluation && !self.first_finish_shown {
                    self.first_finish_shown = true;
                    self.println(&format!(
                        "first finish: episode {} after {:.1} min, lap {:.2} s",
                        report.episode,
                        report.wall_seconds / 60.0,
                        report.lap_time.unwrap_or(f64::NAN)
                    ));
                }
                self.bar.set_position(report.env_steps);
            }
            TrainEvent::Evaluation(evaluations) => {
                for evaluation in evaluations.iter() {
                    let r = &evaluation.report;
                    let outcome = match (r.finished, r.lap_time) {
                        (true, Some(lap)) => format!("lap {lap:.2} s"),
                        _ => format!("{} steps without a finish", r.length),
                    };
                    self.println(&format!(
                        "evaluation at step {}: return {:.1}, {outcome}",
                        r.env_steps, r.episode_return
                    ));
                }
                self.last_evaluation = Some(EvaluationSummary::of(evaluations));
            }
            TrainEvent::Updates(stats) => self.updates_per_second = stats.updates_per_second,
            TrainEvent::Checkpoint(_) => {}
            TrainEvent::BestPolicy(score) => {
                let laps = score.mean_lap_time.map_or(String::new(), |lap| {
                    format!(", every lap finished, mean {lap:.2} s")
                });
                self.println(&format!(
                    "new best policy at step {}: mean evaluation return {:.1}{laps}",
                    score.env_steps, score.mean_return
                ));
            }
        }
        self.best_lap = log.best_lap();
        self.refresh();
    }

    fn refresh(&self) {
        let weights = self
            .weights_version
            .map_or(String::new(), |v| format!("  weights v{v}"));
        let evaluation = match self.last_evaluation {
            None => "-".into(),
            Some(e) => match e.mean_finished_lap {
                Some(lap) => format!(
                    "{:.1}, {:.0} % finished in {lap:.2} s",
                    e.mean_return,
                    100.0 * e.finished_fraction
                ),
                None => format!("{:.1}, no finish", e.mean_return),
            },
        };
        self.bar.set_message(format!(
            "return {:.1}  eval {evaluation}  best eval lap {}  {:.0} updates/s{weights}",
            self.last_return,
            self.best_lap
                .map_or("-".into(), |lap| format!("{lap:.2} s")),
            self.updates_per_second
        ));
    }
}
