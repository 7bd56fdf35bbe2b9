//! A simulated multi-axis translation stage behind the `drivers` crate's `Stage` trait: the
//! drivers' stage model (`allphotons_drivers::model::stage`, the one the APT and Zaber
//! emulators and fakes drive) on a real-time clock, with soft limits and the homing
//! requirement on top.
//!
//! Each axis has soft limits, a homing requirement, and a trapezoidal velocity profile
//! (acceleration `a` up to the velocity `v`, cruise, deceleration), so a move of `D` mm takes
//! `D / v + v / a` seconds when it reaches cruise speed (`D >= v^2 / a`) and `2 sqrt(D / a)`
//! otherwise. Moves run in real time: [`Stage::position`] reports where the carriage is now,
//! [`Stage::wait_move_complete`] sleeps until the move ends (or fails with `Timeout`, the move
//! going on), a new move started during a move starts from where the carriage is, and
//! [`Stage::stop`] halts it where it is.
//!
//! Soft limits are checked before a move starts (nothing moves on an out-of-range target), as
//! the drivers do. Moves are refused with `Rejected` until the axis has been homed (its homing
//! move has ended; a stopped homing leaves it un-homed), as on the APT and Zaber controllers
//! after power-up.
//!
//! [`StageHandle`] shares the state: the hidden tag scene ([`crate::scene`]) reads the
//! carriage position through it at the time of every frame, and tests read it while the stage
//! itself has moved to the daemon's device thread.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use allphotons_drivers::device::{Instrument, SoftLimits, Stage};
use allphotons_drivers::model::stage::{self, AxisMechanics, StageModel};
use allphotons_drivers::{Error, Result};

/// One axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisConfig {
    /// Soft travel limits, mm.
    pub limits: SoftLimits,
    /// Cruise velocity, mm/s (> 0).
    pub velocity_mm_s: f64,
    /// Acceleration and deceleration, mm/s^2 (> 0).
    pub acceleration_mm_s2: f64,
    /// Where homing leaves the carriage, mm (within the limits).
    pub home_mm: f64,
    /// Where the carriage is at power-up (not yet homed), mm.
    pub power_up_mm: f64,
}

impl AxisConfig {
    /// A 50 mm axis (0..50 mm) at 10 mm/s and 100 mm/s^2, homing to 0, powered up at 0.
    pub fn travel_50mm() -> Self {
        Self {
            limits: SoftLimits {
                min_mm: 0.0,
                max_mm: 50.0,
            },
            velocity_mm_s: 10.0,
            acceleration_mm_s2: 100.0,
            home_mm: 0.0,
            power_up_mm: 0.0,
        }
    }

    /// Duration of a move of `distance_mm` (trapezoidal profile; see the module docs), s.
    pub fn move_time_s(&self, distance_mm: f64) -> f64 {
        stage::move_time_s(
            distance_mm,
            self.velocity_mm_s,
            Some(self.acceleration_mm_s2),
        )
    }

    /// Distance covered `t` seconds into a move of `distance_mm` (clamped to the move).
    #[cfg(test)]
    fn covered(&self, distance_mm: f64, t: f64) -> f64 {
        stage::covered_mm(
            distance_mm,
            t,
            self.velocity_mm_s,
            Some(self.acceleration_mm_s2),
        )
    }

    fn mechanics(&self) -> AxisMechanics {
        AxisMechanics {
            velocity_mm_s: self.velocity_mm_s,
            acceleration_mm_s2: Some(self.acceleration_mm_s2),
            home_mm: self.home_mm,
            start_mm: self.power_up_mm,
        }
    }

    fn validate(&self, axis: usize) -> Result<()> {
        let l = self.limits;
        let bad = |what: &str, v: f64| {
            Err(Error::Unsupported {
                what: format!("simulated stage axis {axis}: {what} = {v}"),
            })
        };
        if !(l.min_mm.is_finite() && l.max_mm.is_finite() && l.min_mm < l.max_mm) {
            return bad("soft limits min_mm (must be below max_mm)", l.min_mm);
        }
        if !(self.velocity_mm_s > 0.0 && self.velocity_mm_s.is_finite()) {
            return bad("velocity_mm_s", self.velocity_mm_s);
        }
        if !(self.acceleration_mm_s2 > 0.0 && self.acceleration_mm_s2.is_finite()) {
            return bad("acceleration_mm_s2", self.acceleration_mm_s2);
        }
        if !(self.home_mm >= l.min_mm && self.home_mm <= l.max_mm) {
            return bad("home_mm (must lie within the soft limits)", self.home_mm);
        }
        if !self.power_up_mm.is_finite() {
            return bad("power_up_mm", self.power_up_mm);
        }
        Ok(())
    }
}

/// Shared view of a simulated stage's state; cloning shares it.
#[derive(Debug, Clone)]
pub struct StageHandle {
    model: StageModel,
    /// The model's clock: time since the stage was made.
    epoch: Instant,
    moves_started: Arc<AtomicU64>,
}

impl StageHandle {
    fn now(&self) -> Duration {
        self.epoch.elapsed()
    }

    /// Where every axis is now, mm.
    pub fn positions(&self) -> Vec<f64> {
        let now = self.now();
        (0..self.model.axes())
            .map(|a| self.model.settle(a, now).unwrap_or(f64::NAN))
            .collect()
    }

    /// Whether any axis is moving now.
    pub fn moving(&self) -> bool {
        let now = self.now();
        (0..self.model.axes()).any(|a| self.model.moving(a, now).ok().flatten().is_some())
    }

    /// Moves started so far (homing included), for tests that check nothing was sent.
    pub fn moves_started(&self) -> u64 {
        self.moves_started.load(Ordering::Relaxed)
    }
}

/// The simulated stage: the drivers' stage model on a real-time clock, with soft limits and
/// the homing requirement of a controller after power-up.
#[derive(Debug)]
pub struct SimStage {
    state: StageHandle,
    axes: Vec<AxisConfig>,
}

impl SimStage {
    /// A stage with the given axes (each checked), not homed, at their power-up positions.
    pub fn new(axes: Vec<AxisConfig>) -> Result<Self> {
        if axes.is_empty() {
            return Err(Error::Unsupported {
                what: "a simulated stage without axes".into(),
            });
        }
        for (i, a) in axes.iter().enumerate() {
            a.validate(i)?;
        }
        let mechanics: Vec<AxisMechanics> = axes.iter().map(AxisConfig::mechanics).collect();
        // No mechanical end: the soft limits, checked before a move starts, bound it.
        let model = StageModel::with_axes((f64::NEG_INFINITY, f64::INFINITY), &mechanics);
        Ok(Self {
            state: StageHandle {
                model,
                epoch: Instant::now(),
                moves_started: Arc::new(AtomicU64::new(0)),
            },
            axes,
        })
    }

    /// The two-axis scan stage of the tag experiments: two [`AxisConfig::travel_50mm`] axes.
    pub fn two_axis() -> Self {
        Self::new(vec![AxisConfig::travel_50mm(); 2]).expect("valid built-in axes")
    }

    /// A handle on the state (keep a clone to watch the stage).
    pub fn handle(&self) -> StageHandle {
        self.state.clone()
    }

    fn check_axis(&self, axis: usize) -> Result<()> {
        if axis < self.axes.len() {
            Ok(())
        } else {
            Err(Error::out_of_range(
                "stage axis",
                axis as f64,
                0.0,
                (self.axes.len() - 1) as f64,
            ))
        }
    }

    fn start_move(&mut self, axis: usize, target: impl FnOnce(f64) -> f64) -> Result<()> {
        self.check_axis(axis)?;
        let model = &self.state.model;
        let now = self.state.now();
        let here = model.settle(axis, now)?;
        if !model.homed(axis)? {
            return Err(Error::Rejected {
                reason: format!("stage axis {axis} is not homed; home it first (and wait for the homing move to end)"),
            });
        }
        let to = target(here);
        self.axes[axis].limits.check(axis, to)?;
        model.move_to(axis, to, now)?;
        self.state.moves_started.fetch_add(1, Ordering::Relaxed);
        Ok(())
    }

    /// Waits for the motion of `axis` to end (at most `timeout`); returns the position.
    fn wait(&mut self, axis: usize, timeout: Duration) -> Result<f64> {
        self.check_axis(axis)?;
        let model = &self.state.model;
        let now = self.state.now();
        model.settle(axis, now)?;
        let end = model.motion_end(axis)?;
        if let Some(end) = end {
            let r = end.saturating_sub(now);
            if r > timeout {
                std::thread::sleep(timeout);
                return Err(Error::Timeout {
                    waited_ms: timeout.as_millis() as u64,
                    attempts: 1,
                });
            }
            std::thread::sleep(r);
        }
        // The sleep may end a hair early on some clocks: the move is over, settle it there.
        model.settle(axis, end.map_or(now, |e| e.max(self.state.now())))
    }
}

impl Stage for SimStage {
    fn axes(&self) -> usize {
        self.axes.len()
    }

    fn limits(&self, axis: usize) -> Result<SoftLimits> {
        self.check_axis(axis)?;
        Ok(self.axes[axis].limits)
    }

    fn home(&mut self, axis: usize, timeout: Duration) -> Result<()> {
        self.check_axis(axis)?;
        self.state.model.home(axis, self.state.now())?;
        self.state.moves_started.fetch_add(1, Ordering::Relaxed);
        self.wait(axis, timeout).map(|_| ())
    }

    fn move_absolute(&mut self, axis: usize, mm: f64) -> Result<()> {
        self.start_move(axis, |_| mm)
    }

    fn move_relative(&mut self, axis: usize, mm: f64) -> Result<()> {
        self.start_move(axis, |here| here + mm)
    }

    fn wait_move_complete(&mut self, axis: usize, timeout: Duration) -> Result<f64> {
        self.wait(axis, timeout)
    }

    fn position(&mut self, axis: usize) -> Result<f64> {
        self.check_axis(axis)?;
        self.state.model.settle(axis, self.state.now())
    }

    fn stop(&mut self, axis: usize) -> Result<()> {
        self.check_axis(axis)?;
        // A stopped homing move leaves the axis un-homed.
        let now = self.state.now();
        self.state.model.stop(axis, now)?;
        self.state.model.settle(axis, now).map(|_| ())
    }
}

impl Instrument for SimStage {
    fn describe(&self) -> String {
        format!("simulated {}-axis translation stage", self.axes())
    }
    fn as_stage(&mut self) -> Option<&mut dyn Stage> {
        Some(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fast() -> AxisConfig {
        AxisConfig {
            velocity_mm_s: 200.0,
            acceleration_mm_s2: 4000.0,
            ..AxisConfig::travel_50mm()
        }
    }

    #[test]
    fn move_time_follows_the_trapezoidal_profile() {
        let a = AxisConfig::travel_50mm();
        // 10 mm at 10 mm/s, 100 mm/s^2: cruise reached (1 mm < 10 mm), 1 s + 0.1 s.
        assert!((a.move_time_s(10.0) - 1.1).abs() < 1e-12);
        // 0.25 mm: triangular, 2 sqrt(0.25 / 100) = 0.1 s.
        assert!((a.move_time_s(-0.25) - 0.1).abs() < 1e-12);
        // The profile covers the whole distance, half of it at half time (symmetry).
        assert!((a.covered(10.0, 1.1) - 10.0).abs() < 1e-12);
        assert!((a.covered(10.0, 0.55) - 5.0).abs() < 1e-12);
        assert!((a.covered(-0.25, 0.05) + 0.125).abs() < 1e-12);
    }

    #[test]
    fn homing_limits_moves_and_move_complete() {
        let mut st = SimStage::new(vec![fast(); 2]).unwrap();
        let h = st.handle();
        // Not homed: refused, nothing moves.
        let e = st.move_absolute(0, 5.0).unwrap_err();
        assert!(matches!(e, Error::Rejected { .. }), "{e}");
        st.home(0, Duration::from_secs(1)).unwrap();
        st.home(1, Duration::from_secs(1)).unwrap();
        let before = h.moves_started();
        // Soft limits: checked before anything moves.
        let e = st.move_absolute(1, 50.5).unwrap_err();
        assert!(matches!(e, Error::OutOfRange { .. }), "{e}");
        let e = st.move_relative(0, -0.1).unwrap_err();
        assert!(matches!(e, Error::OutOfRange { .. }), "{e}");
        assert_eq!(h.moves_started(), before);
        assert!(st.move_absolute(2, 1.0).is_err());
        // 20 mm at 200 mm/s, 4000 mm/s^2: 0.1 s + 0.05 s; the wait ends after it.
        let t = Instant::now();
        st.move_absolute(0, 20.0).unwrap();
        let end = st.wait_move_complete(0, Duration::from_secs(5)).unwrap();
        assert_eq!(end, 20.0);
        assert!(t.elapsed() >= Duration::from_secs_f64(0.15));
        assert!(!h.moving());
        st.move_relative(1, 2.5).unwrap();
        assert_eq!(
            st.wait_move_complete(1, Duration::from_secs(5)).unwrap(),
            2.5
        );
        assert_eq!(h.positions(), vec![20.0, 2.5]);

        // A slow axis (10 mm/s): 40 mm take 4.1 s, so the checks below see it moving even on
        // a loaded machine.
        // Homing from 40 mm takes 4.1 s: a short timeout fails, and until the homing move
        // ends the axis is not homed.
        let mut far = SimStage::new(vec![AxisConfig {
            power_up_mm: 40.0,
            ..AxisConfig::travel_50mm()
        }])
        .unwrap();
        let e = far.home(0, Duration::from_millis(20)).unwrap_err();
        assert!(matches!(e, Error::Timeout { .. }), "{e}");
        let e = far.move_absolute(0, 1.0).unwrap_err();
        assert!(matches!(e, Error::Rejected { .. }), "{e}");
        far.stop(0).unwrap();
        assert!(
            far.move_absolute(0, 1.0).is_err(),
            "a stopped homing leaves it un-homed"
        );
        let mut slow = SimStage::new(vec![AxisConfig::travel_50mm()]).unwrap();
        slow.home(0, Duration::from_secs(1)).unwrap();
        slow.move_absolute(0, 40.0).unwrap();
        assert!(slow.handle().moving());
        // A timeout shorter than the move fails and leaves it going.
        let e = slow
            .wait_move_complete(0, Duration::from_millis(20))
            .unwrap_err();
        assert!(matches!(e, Error::Timeout { .. }), "{e}");
        // Stop halts the carriage where it is: past the start (20 ms slept), short of 40 mm.
        slow.stop(0).unwrap();
        let p = slow.position(0).unwrap();
        assert!(p > 0.0 && p < 40.0, "{p}");
        assert!(!slow.handle().moving());
        assert_eq!(slow.wait_move_complete(0, Duration::ZERO).unwrap(), p);
    }
}
