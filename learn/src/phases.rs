//! Where an update's time goes: wall-clock time per phase (sampling, the target, each loss and
//! optimiser step, Polyak), for `rtrl bench --learn`. Off, it costs one branch a phase.

use std::time::{Duration, Instant};

use tch::Device;

/// Accumulates the time between consecutive [`PhaseClock::lap`]s under the phase each names.
pub struct PhaseClock {
    /// Waited on at each lap so that a GPU's queued kernels count in their phase.
    device: Device,
    running: Option<Instant>,
    phases: Vec<(&'static str, Duration)>,
}

impl PhaseClock {
    /// A clock that measures nothing: what training updates with.
    pub fn off() -> Self {
        Self {
            device: Device::Cpu,
            running: None,
            phases: Vec::new(),
        }
    }

    /// A clock that measures the phases of updates on `device`.
    pub fn on(device: Device) -> Self {
        Self {
            device,
            running: Some(Instant::now()),
            phases: Vec::new(),
        }
    }

    /// Ends `phase`: the time since the previous lap is added to it.
    pub fn lap(&mut self, phase: &'static str) {
        let Some(started) = self.running else {
            return;
        };
        if let Device::Cuda(index) = self.device {
            tch::Cuda::synchronize(index as i64);
        }
        let now = Instant::now();
        match self.phases.iter_mut().find(|(name, _)| *name == phase) {
            Some((_, total)) => *total += now - started,
            None => self.phases.push((phase, now - started)),
        }
        self.running = Some(now);
    }

    /// Starts timing afresh (the time since the last lap counts in no phase).
    pub fn restart(&mut self) {
        if self.running.is_some() {
            self.running = Some(Instant::now());
        }
    }

    /// Each phase's total, in the order they first ran.
    pub fn phases(&self) -> &[(&'static str, Duration)] {
        &self.phases
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn laps_add_up_per_phase_and_an_off_clock_records_nothing() {
        let mut clock = PhaseClock::on(Device::Cpu);
        for _ in 0..3 {
            clock.lap("a");
            std::thread::sleep(Duration::from_millis(2));
            clock.lap("b");
        }
        let names: Vec<&str> = clock.phases().iter().map(|(name, _)| *name).collect();
        assert_eq!(names, ["a", "b"]);
        assert!(clock.phases()[1].1 >= Duration::from_millis(6));
        let mut off = PhaseClock::off();
        off.lap("a");
        assert!(off.phases().is_empty());
    }
}
