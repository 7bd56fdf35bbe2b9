//! The stage state the APT and Zaber machines drive ([`super::apt`], [`super::zaber`]):
//! positions in mm, moves that take time at a set velocity, homing, stop, and the completion
//! events a controller reports when a motion ends.
//!
//! The model has no clock of its own: every call takes `now`, a time on any clock that only
//! moves forward (the emulators of `allphotons_sim_devices::emu` pass the time since they
//! started, the in-memory fakes of `crate::testing` a clock of their own, unit tests plain
//! values), so nothing here sleeps and tests of the model are not timed. Cloning a
//! [`StageModel`] shares it, so a test can watch the stage an emulator drives.
//!
//! The protocol machines convert mm to their device units; the model knows only mm.

use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use crate::{Error, Result};

/// Stage parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct StageModelConfig {
    /// Number of axes.
    pub axes: usize,
    /// Mechanical travel of every axis, mm: moves beyond it stop at the end (limit switch).
    pub travel_mm: (f64, f64),
    /// Speed of every move and of homing, mm/s, until an axis is given its own
    /// ([`StageModel::set_velocity_mm_s`]).
    pub velocity_mm_s: f64,
    /// Where the axes are at power-up (not homed), mm.
    pub start_mm: f64,
}

impl Default for StageModelConfig {
    /// Two axes, 0-50 mm travel (an MTS50-like stage), 10 mm/s, powered up at 5 mm.
    fn default() -> Self {
        StageModelConfig {
            axes: 2,
            travel_mm: (0.0, 50.0),
            velocity_mm_s: 10.0,
            start_mm: 5.0,
        }
    }
}

/// What kind of motion ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Completion {
    /// A move reached its target.
    Moved,
    /// Homing reached the home position (0 mm) and set the reference.
    Homed,
    /// A stop command ended the motion early.
    Stopped,
}

/// A motion that has ended and not yet been reported.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Finished {
    /// The axis (0-based).
    pub axis: usize,
    /// How it ended.
    pub kind: Completion,
    /// Where the axis stopped, mm.
    pub position_mm: f64,
    /// The move was cut short by the end of travel.
    pub at_limit: bool,
}

#[derive(Debug, Clone, Copy)]
struct Motion {
    from: f64,
    to: f64,
    t0: Duration,
    t1: Duration,
    kind: Completion,
    at_limit: bool,
}

impl Motion {
    fn position(&self, now: Duration) -> f64 {
        if now >= self.t1 || self.t1 <= self.t0 {
            return self.to;
        }
        let f = (now - self.t0).as_secs_f64() / (self.t1 - self.t0).as_secs_f64();
        self.from + (self.to - self.from) * f
    }
}

#[derive(Debug, Clone, Copy)]
struct Axis {
    /// Position when no motion is pending.
    rest: f64,
    homed: bool,
    /// Speed of this axis's moves and homing, mm/s.
    velocity: f64,
    /// The current (or last, not yet reported) motion.
    motion: Option<Motion>,
}

#[derive(Debug)]
struct StageState {
    config: StageModelConfig,
    axes: Vec<Axis>,
}

/// The shared stage model; cloning shares it.
#[derive(Debug, Clone)]
pub struct StageModel(Arc<Mutex<StageState>>);

impl StageModel {
    /// A stage at `config.start_mm` on every axis, not homed.
    pub fn new(config: StageModelConfig) -> Self {
        let axis = Axis {
            rest: config.start_mm,
            homed: false,
            velocity: config.velocity_mm_s,
            motion: None,
        };
        StageModel(Arc::new(Mutex::new(StageState {
            axes: vec![axis; config.axes],
            config,
        })))
    }

    fn lock(&self) -> MutexGuard<'_, StageState> {
        // Plain numbers stay valid when a holder panicked.
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Number of axes.
    pub fn axes(&self) -> usize {
        self.lock().axes.len()
    }

    /// The configuration.
    pub fn config(&self) -> StageModelConfig {
        self.lock().config.clone()
    }

    /// Sets the mechanical travel of every axis, mm (a limit switch moved: later moves stop
    /// at the new ends; a motion under way keeps its target).
    pub fn set_travel_mm(&self, travel_mm: (f64, f64)) {
        self.lock().config.travel_mm = travel_mm;
    }

    fn check_axis(s: &StageState, axis: usize) -> Result<()> {
        if axis < s.axes.len() {
            Ok(())
        } else {
            Err(Error::out_of_range(
                "simulated stage axis",
                axis as f64,
                0.0,
                s.axes.len().saturating_sub(1) as f64,
            ))
        }
    }

    fn here(a: &Axis, now: Duration) -> f64 {
        a.motion.map_or(a.rest, |m| m.position(now))
    }

    /// Where `axis` is at `now`, mm.
    pub fn position_mm(&self, axis: usize, now: Duration) -> Result<f64> {
        let s = self.lock();
        Self::check_axis(&s, axis)?;
        Ok(Self::here(&s.axes[axis], now))
    }

    /// Whether `axis` is still moving at `now`, and if so how.
    pub fn moving(&self, axis: usize, now: Duration) -> Result<Option<Completion>> {
        let s = self.lock();
        Self::check_axis(&s, axis)?;
        Ok(s.axes[axis]
            .motion
            .filter(|m| now < m.t1 && m.kind != Completion::Stopped)
            .map(|m| m.kind))
    }

    /// Whether `axis` has been homed since power-up.
    pub fn homed(&self, axis: usize) -> Result<bool> {
        let s = self.lock();
        Self::check_axis(&s, axis)?;
        Ok(s.axes[axis].homed)
    }

    fn start(&self, axis: usize, target: f64, kind: Completion, now: Duration) -> Result<()> {
        let mut s = self.lock();
        Self::check_axis(&s, axis)?;
        if !target.is_finite() {
            return Err(Error::out_of_range(
                "simulated stage target (mm)",
                target,
                s.config.travel_mm.0,
                s.config.travel_mm.1,
            ));
        }
        let (lo, hi) = s.config.travel_mm;
        let a = &mut s.axes[axis];
        let v = a.velocity.max(1e-9);
        let from = Self::here(a, now);
        let to = target.clamp(lo, hi);
        let t1 = now + Duration::from_secs_f64((to - from).abs() / v);
        a.rest = from;
        a.motion = Some(Motion {
            from,
            to,
            t0: now,
            t1,
            kind,
            at_limit: to != target,
        });
        Ok(())
    }

    /// The speed of `axis`'s moves and homing, mm/s (at first the configuration's).
    pub fn velocity_mm_s(&self, axis: usize) -> Result<f64> {
        let s = self.lock();
        Self::check_axis(&s, axis)?;
        Ok(s.axes[axis].velocity)
    }

    /// Sets the speed of `axis`'s later moves and homing (a motion under way keeps its
    /// speed); refuses a speed that is not finite and > 0.
    pub fn set_velocity_mm_s(&self, axis: usize, mm_s: f64) -> Result<()> {
        let mut s = self.lock();
        Self::check_axis(&s, axis)?;
        if !(mm_s.is_finite() && mm_s > 0.0) {
            return Err(Error::out_of_range(
                "simulated stage velocity (mm/s)",
                mm_s,
                0.0,
                f64::INFINITY,
            ));
        }
        s.axes[axis].velocity = mm_s;
        Ok(())
    }

    /// Starts a move of `axis` to `mm` (a new move replaces one under way; a target beyond
    /// the travel stops at its end, as at a limit switch).
    pub fn move_to(&self, axis: usize, mm: f64, now: Duration) -> Result<()> {
        self.start(axis, mm, Completion::Moved, now)
    }

    /// Starts a move of `axis` by `mm`.
    pub fn move_by(&self, axis: usize, mm: f64, now: Duration) -> Result<()> {
        let here = self.position_mm(axis, now)?;
        self.move_to(axis, here + mm, now)
    }

    /// Starts homing `axis`: it travels to 0 mm and is homed when it arrives.
    pub fn home(&self, axis: usize, now: Duration) -> Result<()> {
        self.start(axis, 0.0, Completion::Homed, now)
    }

    /// Stops `axis` where it is at `now`; a motion under way ends as [`Completion::Stopped`].
    pub fn stop(&self, axis: usize, now: Duration) -> Result<()> {
        let mut s = self.lock();
        Self::check_axis(&s, axis)?;
        let a = &mut s.axes[axis];
        let here = Self::here(a, now);
        a.motion = Some(Motion {
            from: here,
            to: here,
            t0: now,
            t1: now,
            kind: Completion::Stopped,
            at_limit: false,
        });
        Ok(())
    }

    /// When the last motion not yet reported ends (`None`: none pending); a clock advanced
    /// to it sees every motion complete.
    pub fn settles_at(&self) -> Option<Duration> {
        self.lock()
            .axes
            .iter()
            .filter_map(|a| a.motion.map(|m| m.t1))
            .max()
    }

    /// Motions that have ended by `now`, each reported once.
    pub fn completions(&self, now: Duration) -> Vec<Finished> {
        let mut s = self.lock();
        let mut out = Vec::new();
        for (i, a) in s.axes.iter_mut().enumerate() {
            let Some(m) = a.motion.filter(|m| now >= m.t1) else {
                continue;
            };
            a.rest = m.to;
            a.motion = None;
            if m.kind == Completion::Homed {
                a.homed = true;
            }
            out.push(Finished {
                axis: i,
                kind: m.kind,
                position_mm: m.to,
                at_limit: m.at_limit,
            });
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: fn(f64) -> Duration = Duration::from_secs_f64;

    #[test]
    fn a_move_takes_distance_over_velocity_and_completes_once() {
        let st = StageModel::new(StageModelConfig::default());
        st.move_to(0, 25.0, S(1.0)).unwrap();
        // 20 mm at 10 mm/s: 2 s; halfway after 1 s.
        assert!((st.position_mm(0, S(2.0)).unwrap() - 15.0).abs() < 1e-9);
        assert_eq!(st.moving(0, S(2.0)).unwrap(), Some(Completion::Moved));
        assert!(st.completions(S(2.9)).is_empty());
        let done = st.completions(S(3.0));
        assert_eq!(
            done,
            vec![Finished {
                axis: 0,
                kind: Completion::Moved,
                position_mm: 25.0,
                at_limit: false
            }]
        );
        assert!(st.completions(S(4.0)).is_empty());
        assert_eq!(st.position_mm(0, S(4.0)).unwrap(), 25.0);
        assert_eq!(st.position_mm(1, S(4.0)).unwrap(), 5.0);
        assert!(!st.homed(0).unwrap());
    }

    #[test]
    fn homing_sets_the_reference_and_stop_ends_a_move_where_it_is() {
        let st = StageModel::new(StageModelConfig::default());
        st.home(1, S(0.0)).unwrap();
        assert!(!st.homed(1).unwrap());
        let done = st.completions(S(0.5));
        assert_eq!(done.len(), 1);
        assert_eq!((done[0].axis, done[0].kind), (1, Completion::Homed));
        assert!(st.homed(1).unwrap());
        st.move_to(1, 10.0, S(1.0)).unwrap();
        st.stop(1, S(1.25)).unwrap();
        let done = st.completions(S(1.25));
        assert_eq!(done[0].kind, Completion::Stopped);
        assert!((done[0].position_mm - 2.5).abs() < 1e-9);
        assert_eq!(st.position_mm(1, S(9.0)).unwrap(), 2.5);
    }

    #[test]
    fn a_per_axis_velocity_sets_the_time_of_later_moves_only() {
        let st = StageModel::new(StageModelConfig::default());
        st.move_to(0, 15.0, S(0.0)).unwrap();
        st.set_velocity_mm_s(0, 5.0).unwrap();
        // The move under way keeps 10 mm/s: 10 mm in 1 s.
        assert_eq!(st.completions(S(1.0)).len(), 1);
        assert_eq!(st.velocity_mm_s(0).unwrap(), 5.0);
        assert_eq!(st.velocity_mm_s(1).unwrap(), 10.0);
        // The next one goes at 5 mm/s: 10 mm in 2 s.
        st.move_to(0, 5.0, S(1.0)).unwrap();
        assert!(st.completions(S(2.9)).is_empty());
        assert_eq!(st.completions(S(3.0))[0].position_mm, 5.0);
        assert!(st.set_velocity_mm_s(0, 0.0).is_err());
        assert!(st.set_velocity_mm_s(0, f64::NAN).is_err());
        assert!(st.set_velocity_mm_s(2, 1.0).is_err());
    }

    #[test]
    fn a_target_beyond_the_travel_stops_at_the_limit_and_bad_axes_are_refused() {
        let st = StageModel::new(StageModelConfig::default());
        st.move_to(0, 80.0, S(0.0)).unwrap();
        let done = st.completions(S(10.0));
        assert_eq!(done[0].position_mm, 50.0);
        assert!(done[0].at_limit);
        assert!(matches!(
            st.move_to(2, 1.0, S(0.0)),
            Err(Error::OutOfRange { .. })
        ));
        assert!(st.move_to(0, f64::NAN, S(0.0)).is_err());
    }
}
