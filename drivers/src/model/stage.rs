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
//!
//! The simulated rig's stage (`allphotons_sim_devices::stage::SimStage`, behind the drivers'
//! `Stage` trait) is this model too, on a real-time clock, with per-axis mechanics
//! ([`StageModel::with_axes`]): a trapezoidal velocity profile (acceleration `a` up to the
//! velocity `v`, cruise, deceleration), so a move of `D` mm takes `D / v + v / a` seconds when
//! it reaches cruise speed (`D >= v^2 / a`) and `2 sqrt(D / a)` otherwise
//! ([`move_time_s`]). Without an acceleration a move runs at `v` throughout (`D / v`).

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

/// One axis's own mechanics ([`StageModel::with_axes`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisMechanics {
    /// Cruise velocity, mm/s (> 0).
    pub velocity_mm_s: f64,
    /// Acceleration and deceleration, mm/s^2; `None`: the velocity at once.
    pub acceleration_mm_s2: Option<f64>,
    /// Where homing takes the axis, mm.
    pub home_mm: f64,
    /// Where the axis is at power-up (not homed), mm.
    pub start_mm: f64,
}

/// Duration of a move of `distance_mm` at `velocity_mm_s` with `acceleration_mm_s2` (`None`:
/// at the velocity throughout), s.
pub fn move_time_s(distance_mm: f64, velocity_mm_s: f64, acceleration_mm_s2: Option<f64>) -> f64 {
    let d = distance_mm.abs();
    let v = velocity_mm_s;
    match acceleration_mm_s2 {
        None => d / v,
        Some(a) if d >= v * v / a => d / v + v / a,
        Some(a) => 2.0 * (d / a).sqrt(),
    }
}

/// Distance covered `t` seconds into a move of `distance_mm` (clamped to the move), signed as
/// the move, with the profile of [`move_time_s`].
pub fn covered_mm(
    distance_mm: f64,
    t: f64,
    velocity_mm_s: f64,
    acceleration_mm_s2: Option<f64>,
) -> f64 {
    let d = distance_mm.abs();
    let total = move_time_s(d, velocity_mm_s, acceleration_mm_s2);
    let t = t.clamp(0.0, total);
    let s = match acceleration_mm_s2 {
        None => velocity_mm_s * t,
        Some(a) => {
            // Peak speed: the cruise velocity, or lower on a short (triangular) move.
            let vp = velocity_mm_s.min((d * a).sqrt());
            let ta = vp / a;
            if t <= ta {
                0.5 * a * t * t
            } else if t <= total - ta {
                0.5 * a * ta * ta + vp * (t - ta)
            } else {
                let r = total - t;
                d - 0.5 * a * r * r
            }
        }
    };
    s.min(d) * distance_mm.signum()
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
    /// Homing reached the home position (0 mm unless the axis has its own) and set the
    /// reference.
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
    /// The profile's velocity and acceleration (`None`: constant speed).
    velocity: f64,
    acceleration: Option<f64>,
}

impl Motion {
    fn position(&self, now: Duration) -> f64 {
        if now >= self.t1 || self.t1 <= self.t0 {
            return self.to;
        }
        let dt = (now - self.t0).as_secs_f64();
        match self.acceleration {
            None => {
                let f = dt / (self.t1 - self.t0).as_secs_f64();
                self.from + (self.to - self.from) * f
            }
            Some(_) => {
                self.from + covered_mm(self.to - self.from, dt, self.velocity, self.acceleration)
            }
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Axis {
    /// Position when no motion is pending.
    rest: f64,
    homed: bool,
    /// Speed of this axis's moves and homing, mm/s.
    velocity: f64,
    /// Acceleration of its moves, mm/s^2 (`None`: constant speed).
    acceleration: Option<f64>,
    /// Where homing takes it, mm.
    home: f64,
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
        let axis = AxisMechanics {
            velocity_mm_s: config.velocity_mm_s,
            acceleration_mm_s2: None,
            home_mm: 0.0,
            start_mm: config.start_mm,
        };
        let axes = vec![axis; config.axes];
        Self::with_axes(config.travel_mm, &axes)
    }

    /// A stage of `axes`, each with its own mechanics, within `travel_mm`, not homed.
    pub fn with_axes(travel_mm: (f64, f64), axes: &[AxisMechanics]) -> Self {
        let config = StageModelConfig {
            axes: axes.len(),
            travel_mm,
            velocity_mm_s: axes.first().map_or(0.0, |a| a.velocity_mm_s),
            start_mm: axes.first().map_or(0.0, |a| a.start_mm),
        };
        let axes = axes
            .iter()
            .map(|m| Axis {
                rest: m.start_mm,
                homed: false,
                velocity: m.velocity_mm_s,
                acceleration: m.acceleration_mm_s2,
                home: m.home_mm,
                motion: None,
            })
            .collect();
        StageModel(Arc::new(Mutex::new(StageState { config, axes })))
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
        let t1 = now + Duration::from_secs_f64(move_time_s(to - from, v, a.acceleration));
        a.rest = from;
        // Homing drops the reference until it ends.
        if kind == Completion::Homed {
            a.homed = false;
        }
        a.motion = Some(Motion {
            from,
            to,
            t0: now,
            t1,
            kind,
            at_limit: to != target,
            velocity: v,
            acceleration: a.acceleration,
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

    /// Starts homing `axis`: it loses its reference, travels to its home position (0 mm
    /// unless [`StageModel::with_axes`] gave it another) and is homed when it arrives.
    pub fn home(&self, axis: usize, now: Duration) -> Result<()> {
        let home = {
            let s = self.lock();
            Self::check_axis(&s, axis)?;
            s.axes[axis].home
        };
        self.start(axis, home, Completion::Homed, now)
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
            velocity: a.velocity,
            acceleration: a.acceleration,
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

    /// When `axis`'s motion ends (`None`: none pending).
    pub fn motion_end(&self, axis: usize) -> Result<Option<Duration>> {
        let s = self.lock();
        Self::check_axis(&s, axis)?;
        Ok(s.axes[axis].motion.map(|m| m.t1))
    }

    /// Settles `axis` alone at `now`: a motion that has ended by then is over (reported by
    /// nobody); returns where the axis is.
    pub fn settle(&self, axis: usize, now: Duration) -> Result<f64> {
        let mut s = self.lock();
        Self::check_axis(&s, axis)?;
        let a = &mut s.axes[axis];
        if let Some(m) = a.motion.filter(|m| now >= m.t1) {
            a.rest = m.to;
            a.motion = None;
            a.homed |= m.kind == Completion::Homed;
        }
        Ok(Self::here(a, now))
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

    #[test]
    fn per_axis_mechanics_a_trapezoid_a_home_position_and_homing_drops_the_reference() {
        let axis = AxisMechanics {
            velocity_mm_s: 10.0,
            acceleration_mm_s2: Some(100.0),
            home_mm: 0.25,
            start_mm: 0.0,
        };
        let st = StageModel::with_axes((f64::NEG_INFINITY, f64::INFINITY), &[axis]);
        let ends_at = |t: f64| (st.motion_end(0).unwrap().unwrap().as_secs_f64() - t).abs() < 1e-9;
        // Homing to 0.25 mm: triangular, 2 sqrt(0.25 / 100) = 0.1 s.
        st.home(0, S(0.0)).unwrap();
        assert!(ends_at(0.1));
        assert!((st.position_mm(0, S(0.05)).unwrap() - 0.125).abs() < 1e-9);
        assert!(!st.homed(0).unwrap());
        assert_eq!(st.settle(0, S(0.1)).unwrap(), 0.25);
        assert!(st.homed(0).unwrap());
        // 10 mm at 10 mm/s, 100 mm/s^2: 1 s + 0.1 s; 0.5 mm in the first 0.1 s, then cruise.
        st.move_to(0, 10.25, S(1.0)).unwrap();
        assert!(ends_at(2.1));
        assert!((st.position_mm(0, S(1.1)).unwrap() - 0.75).abs() < 1e-9);
        assert!((st.position_mm(0, S(1.6)).unwrap() - 5.75).abs() < 1e-9);
        assert_eq!(st.settle(0, S(2.1)).unwrap(), 10.25);
        // A second homing drops the reference until it ends; stopped, it leaves none.
        st.home(0, S(3.0)).unwrap();
        assert!(!st.homed(0).unwrap());
        st.stop(0, S(3.5)).unwrap();
        st.settle(0, S(3.5)).unwrap();
        assert!(!st.homed(0).unwrap());
        assert!(st.completions(S(4.0)).is_empty(), "settled, not reported");
        assert!(move_time_s(5.0, 10.0, None) == 0.5 && covered_mm(-5.0, 0.25, 10.0, None) == -2.5);
    }
}
