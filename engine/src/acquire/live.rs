//! The live-reconstruction worker and the newest-only mailbox that feeds it.
//!
//! Policy (issue 6, "data paths with separate policies"): the device session posts the latest
//! cumulative histogram into a one-slot [`Mailbox`]; posting never blocks, and a histogram the
//! worker has not taken yet is replaced by the newer one (counted as merged: the newer
//! cumulative histogram contains it). The worker runs [`Streaming::step`] on the difference to
//! what it has seen and publishes a [`Snapshot`] after every step, so it refreshes as fast as a
//! step takes, never faster than histograms arrive, and never holds up the acquisition.

use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use allphotons_recon::scatter::{Forward, Settings, Streaming};
use serde::Serialize;

/// A one-slot, newest-only channel: `post` replaces an untaken value, `take` waits.
#[derive(Debug)]
pub struct Mailbox<T> {
    slot: Mutex<Slot<T>>,
    ready: Condvar,
}

#[derive(Debug)]
struct Slot<T> {
    value: Option<T>,
    closed: bool,
    posted: u64,
    replaced: u64,
}

/// What [`Mailbox::take`] returned.
#[derive(Debug, PartialEq)]
pub enum Taken<T> {
    /// The newest value.
    Value(T),
    /// Nothing arrived within the timeout.
    Empty,
    /// Closed and drained.
    Closed,
}

impl<T> Default for Mailbox<T> {
    fn default() -> Self {
        Self {
            slot: Mutex::new(Slot {
                value: None,
                closed: false,
                posted: 0,
                replaced: 0,
            }),
            ready: Condvar::new(),
        }
    }
}

impl<T> Mailbox<T> {
    fn lock(&self) -> MutexGuard<'_, Slot<T>> {
        self.slot.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Posts `value` without blocking; returns whether it replaced an untaken one.
    #[cfg(test)]
    pub fn post(&self, value: T) -> bool {
        self.post_merging(value, |_, new| new)
    }

    /// Posts `value` without blocking; an untaken value is replaced by `merge(old, value)`.
    /// Returns whether one was replaced.
    pub fn post_merging(&self, value: T, merge: impl FnOnce(T, T) -> T) -> bool {
        let mut s = self.lock();
        let (value, replaced) = match s.value.take() {
            Some(old) => (merge(old, value), true),
            None => (value, false),
        };
        s.value = Some(value);
        s.posted += 1;
        s.replaced += u64::from(replaced);
        drop(s);
        self.ready.notify_one();
        replaced
    }

    /// No more values; `take` drains the last one, then reports `Closed`.
    pub fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }

    /// Waits at most `timeout` for a value.
    pub fn take(&self, timeout: Duration) -> Taken<T> {
        let deadline = Instant::now() + timeout;
        let mut s = self.lock();
        loop {
            if let Some(v) = s.value.take() {
                return Taken::Value(v);
            }
            if s.closed {
                return Taken::Closed;
            }
            let now = Instant::now();
            if now >= deadline {
                return Taken::Empty;
            }
            s = self
                .ready
                .wait_timeout(s, deadline - now)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }

    /// How many histograms were posted, and how many of them were replaced before they were
    /// taken.
    pub fn counters(&self) -> MailboxCounters {
        let s = self.lock();
        MailboxCounters {
            posted: s.posted,
            replaced: s.replaced,
        }
    }
}

/// What a [`Mailbox`] has seen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MailboxCounters {
    /// Histograms posted.
    pub posted: u64,
    /// Histograms replaced by a newer one before the worker took them (merged).
    pub replaced: u64,
}

/// The cumulative histogram as posted by the device session.
#[derive(Debug, Clone)]
pub struct Cumulative {
    /// Counts, (rows, columns, bins) row-major, as the run's records.
    pub histogram: Arc<Vec<f64>>,
    /// Photons in it.
    pub photons: u64,
    /// When it was posted.
    pub posted: Instant,
    /// When the oldest frame not in any earlier posted histogram arrived from the camera
    /// (`None` when no frame arrived since).
    pub oldest_frame: Option<Instant>,
    /// When the newest frame in it arrived.
    pub newest_frame: Option<Instant>,
}

impl Cumulative {
    /// For [`Mailbox::post_merging`]: the newer histogram contains the older one, and the
    /// older one's first unposted frame is the oldest of both.
    pub fn merge(old: Cumulative, new: Cumulative) -> Cumulative {
        Cumulative {
            oldest_frame: old.oldest_frame.or(new.oldest_frame),
            ..new
        }
    }
}

/// One published live estimate.
#[derive(Debug, Clone, Serialize)]
pub struct Snapshot {
    /// Photons in the histogram the estimate used.
    pub photons: u64,
    /// mu_a, 1/mm.
    pub mu_a_per_mm: f64,
    /// mu_s', 1/mm.
    pub mu_s_prime_per_mm: f64,
    /// 1-sigma counting-noise interval of mu_s', 1/mm (None where it cannot be computed).
    pub mu_s_prime_sigma_per_mm: Option<f64>,
    /// 1-sigma counting-noise interval of mu_a, 1/mm (None where it cannot be computed).
    pub mu_a_sigma_per_mm: Option<f64>,
    /// Rows of the target image.
    pub rows: usize,
    /// Columns of the target image.
    pub cols: usize,
    /// Normalised target image, rows x columns row-major.
    pub target: Vec<f64>,
    /// Relative misfit.
    pub misfit: f64,
    /// Streaming steps so far.
    pub updates: usize,
    /// From posting the histogram to publishing this estimate, ms.
    pub latency_ms: f64,
    /// From the arrival of the oldest frame first included in this estimate to publishing it,
    /// ms: the worst photon's frame-to-snapshot latency (None when no new frame was in it).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub frame_latency_ms: Option<f64>,
    /// From the arrival of the newest frame in this estimate to publishing it, ms.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub newest_frame_latency_ms: Option<f64>,
    /// Reasons for low confidence.
    pub low_confidence: Vec<String>,
    /// Centre of each time bin, ps (the time axis of `curve` and `model_curve`).
    pub time_ps: Vec<f64>,
    /// Pixel-summed photons per time bin.
    pub curve: Vec<f64>,
    /// The current model fit summed over the pixels per time bin, on the data's scale.
    pub model_curve: Vec<f64>,
    /// Photons per pixel summed over time (the time-averaged frame, unnormalised), rows x
    /// columns row-major.
    pub time_averaged: Vec<f64>,
}

/// What the live worker does.
#[derive(Debug)]
pub struct LiveSetup {
    /// The forward model of the run's scene.
    pub forward: Forward,
    /// Reconstruction settings.
    pub settings: Settings,
    /// Extra steps on the final histogram after the acquisition ends.
    pub final_steps: usize,
}

/// The latest snapshot, shared with readers (newest only).
pub type Latest = Arc<Mutex<Option<Snapshot>>>;

/// Worker counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct LiveCounters {
    /// Steps run.
    pub steps: u64,
    /// Steps that failed (logged, skipped).
    pub errors: u64,
    /// CPU seconds the worker spent (None where not measurable).
    pub cpu_s: Option<f64>,
}

/// Runs the worker until the mailbox is closed and drained.
pub fn run(setup: LiveSetup, mailbox: &Mailbox<Cumulative>, latest: &Latest) -> LiveCounters {
    let f = &setup.forward;
    let g = f.grid();
    let (ny, nx, nt) = (g.ny, g.nx, g.nt);
    let time_ps: Vec<f64> = (0..nt).map(|i| g.bin_centre(i)).collect();
    let streaming = Streaming::new(f, setup.settings.clone());
    let mut state = streaming.start();
    let cpu_start = super::cpu::thread_cpu_s();
    let mut counters = LiveCounters::default();
    let mut last: Option<Cumulative> = None;
    let mut delta = vec![0.0; ny * nx * nt];
    let step = |state: &mut allphotons_recon::scatter::StreamState,
                c: &Cumulative,
                counts: &[f64],
                counters: &mut LiveCounters| {
        match streaming.step(std::mem::replace(state, streaming.start()), counts) {
            Ok((next, estimate)) => {
                *state = next;
                counters.steps += 1;
                if let Some(e) = estimate {
                    let snap = Snapshot {
                        photons: c.photons,
                        mu_a_per_mm: e.mu_a,
                        mu_s_prime_per_mm: e.mu_s_prime,
                        mu_s_prime_sigma_per_mm: Some(e.mu_s_prime_sigma).filter(|v| v.is_finite()),
                        mu_a_sigma_per_mm: Some(e.mu_a_sigma).filter(|v| v.is_finite()),
                        rows: ny,
                        cols: nx,
                        target: e.target,
                        misfit: e.relative_misfit,
                        updates: state.updates,
                        latency_ms: c.posted.elapsed().as_secs_f64() * 1e3,
                        frame_latency_ms: c.oldest_frame.map(|t| t.elapsed().as_secs_f64() * 1e3),
                        newest_frame_latency_ms: c
                            .newest_frame
                            .map(|t| t.elapsed().as_secs_f64() * 1e3),
                        low_confidence: e.low_confidence,
                        time_ps: time_ps.clone(),
                        curve: e.curve,
                        model_curve: e.model_curve,
                        time_averaged: c
                            .histogram
                            .chunks(nt.max(1))
                            .map(|p| p.iter().sum())
                            .collect(),
                    };
                    *latest.lock().unwrap_or_else(|p| p.into_inner()) = Some(snap);
                }
                true
            }
            Err(error) => {
                counters.errors += 1;
                tracing::warn!(message = "Live reconstruction step failed.", %error);
                false
            }
        }
    };
    loop {
        match mailbox.take(Duration::from_millis(200)) {
            Taken::Value(c) => {
                // (y, x, t) cumulative -> [t][y][x] increment since the last step.
                for y in 0..ny {
                    for x in 0..nx {
                        for t in 0..nt {
                            let v = c.histogram[(y * nx + x) * nt + t];
                            let i = (t * ny + y) * nx + x;
                            delta[i] = v - state.histogram[i];
                        }
                    }
                }
                if !step(&mut state, &c, &delta, &mut counters) {
                    // A failed step loses its state; start again from the full histogram.
                    state = streaming.start();
                }
                // Final steps add no frames: no frame latency to report for them.
                last = Some(Cumulative {
                    oldest_frame: None,
                    newest_frame: None,
                    ..c
                });
            }
            Taken::Empty => {}
            Taken::Closed => break,
        }
    }
    if let Some(c) = last {
        let zero = vec![0.0; ny * nx * nt];
        for _ in 0..setup.final_steps {
            if !step(&mut state, &c, &zero, &mut counters) {
                break;
            }
        }
    }
    counters.cpu_s = super::cpu::since(cpu_start);
    counters
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mailbox_keeps_only_the_newest_and_never_blocks_the_poster() {
        let m = Mailbox::default();
        assert!(!m.post(1));
        assert!(m.post(2));
        assert!(m.post(3));
        assert_eq!(m.take(Duration::ZERO), Taken::Value(3));
        assert_eq!(m.take(Duration::from_millis(5)), Taken::Empty);
        m.post(4);
        m.close();
        assert_eq!(m.take(Duration::ZERO), Taken::Value(4));
        assert_eq!(m.take(Duration::ZERO), Taken::Closed);
        assert_eq!(
            m.counters(),
            MailboxCounters {
                posted: 4,
                replaced: 2
            }
        );
    }

    #[test]
    fn a_merged_histogram_keeps_the_oldest_unposted_frame() {
        let m = Mailbox::default();
        let t0 = Instant::now();
        let t1 = t0 + Duration::from_millis(10);
        let c = |photons, at| Cumulative {
            histogram: Arc::new(vec![]),
            photons,
            posted: at,
            oldest_frame: Some(at),
            newest_frame: Some(at),
        };
        m.post_merging(c(1, t0), Cumulative::merge);
        assert!(m.post_merging(c(2, t1), Cumulative::merge));
        let Taken::Value(v) = m.take(Duration::ZERO) else {
            panic!("a value was posted")
        };
        assert_eq!(
            (v.photons, v.oldest_frame, v.newest_frame),
            (2, Some(t0), Some(t1))
        );
    }
}
