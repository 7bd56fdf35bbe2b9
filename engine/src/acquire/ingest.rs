//! The ingest thread: reads the camera and sums its frames into the histogram, one thread per
//! acquisition (one thread per device, `docs/design.md` 3).
//!
//! Reading and summing stay on one thread on purpose: a batch of frames is summed while it is
//! still in the cache of the core that decoded (or, simulated, drew) it. Handing raw frames to
//! another thread made summing a sparse frame ~3x dearer (its 2 KiB had to cross cores) and
//! gained nothing, since a frame has to be read before it can be summed.
//!
//! The session thread supervises: it receives what must reach the run (histogram increments
//! on the increment interval, frame gaps) over a bounded channel, appends them to the run
//! writer, posts the cumulative histogram to the live worker, reads the laser status and
//! decides when the acquisition ends. If the session falls behind, the ingest thread waits on
//! the channel and a real camera overruns its own buffer, which its frame counter reports as
//! dropped frames: counted and recorded, never silent. One batch buffer is reused for the
//! whole acquisition, so ingest allocates nothing per frame.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender};
use std::sync::Arc;
use std::thread::{Scope, ScopedJoinHandle};
use std::time::{Duration, Instant};

use allphotons_drivers::codec::spad::{FrameBatch, Mode, RowMask};
use allphotons_drivers::device::SpadCamera;
use allphotons_drivers::Error as DeviceError;

use super::accumulate::Accumulator;
use super::live::Cumulative;
use allphotons_runstore::record::{FrameGap, HistogramIncrement, PhotonBatch};

/// Messages in flight from the ingest thread to the session.
const QUEUE: usize = 64;

/// What the ingest thread hands to the session.
#[derive(Debug)]
pub(super) enum Message {
    /// The frame counter jumped.
    Gap(FrameGap),
    /// The increment since the last one, its detections (photon mode), and the cumulative
    /// histogram including it.
    Increment(HistogramIncrement, Option<PhotonBatch>, Cumulative),
    /// The camera failed (or kept timing out); the thread has stopped reading.
    Failed(DeviceError),
}

/// Counters the ingest thread publishes after every batch.
#[derive(Debug, Default)]
pub(super) struct Counters {
    pub(super) frames: AtomicU64,
    pub(super) photons: AtomicU64,
    pub(super) outside: AtomicU64,
    pub(super) dropped: AtomicU64,
    /// Detections kept (photon mode).
    pub(super) detections: AtomicU64,
}

/// How the ingest thread reads.
#[derive(Debug, Clone, Copy)]
pub(super) struct Plan {
    pub(super) mode: Mode,
    pub(super) rows: RowMask,
    /// Frames asked for per read.
    pub(super) batch: usize,
    /// Wait per read.
    pub(super) read_timeout: Duration,
    /// Consecutive read timeouts tolerated; one more fails the acquisition.
    pub(super) max_timeouts: u32,
    /// How often an increment is taken.
    pub(super) increment_interval: Duration,
    /// Stop reading once this many photons are in (the session then ends the run).
    pub(super) photon_target: Option<u64>,
    /// Photon mode: stop reading once this many detections are kept.
    pub(super) max_detections: Option<u64>,
}

/// The session's end of a running ingest thread.
pub(super) struct Ingest<'scope> {
    messages: Receiver<Message>,
    stop: Arc<AtomicBool>,
    pub(super) counters: Arc<Counters>,
    thread: ScopedJoinHandle<'scope, Option<f64>>,
}

impl<'scope> Ingest<'scope> {
    /// Starts reading `camera` (already streaming) into `acc`.
    pub(super) fn start<'env>(
        scope: &'scope Scope<'scope, 'env>,
        camera: &'scope mut dyn SpadCamera,
        acc: &'scope mut Accumulator,
        plan: Plan,
    ) -> Self {
        let (tx, messages) = sync_channel(QUEUE);
        let stop = Arc::new(AtomicBool::new(false));
        let counters = Arc::new(Counters::default());
        let (flag, published) = (Arc::clone(&stop), Arc::clone(&counters));
        let thread = std::thread::Builder::new()
            .name("ingest".into())
            .spawn_scoped(scope, move || {
                let start = super::cpu::thread_cpu_s();
                run(camera, acc, plan, &flag, &published, &tx);
                super::cpu::since(start)
            })
            .expect("the OS can start a thread");
        Ingest {
            messages,
            stop,
            counters,
            thread,
        }
    }

    /// The next message, waiting at most `wait`; None if none came.
    pub(super) fn next(&self, wait: Duration) -> Option<Message> {
        match self.messages.recv_timeout(wait) {
            Ok(m) => Some(m),
            Err(RecvTimeoutError::Timeout) => None,
            Err(RecvTimeoutError::Disconnected) => {
                Some(Message::Failed(DeviceError::Disconnected {
                    reason: "the ingest thread ended".into(),
                }))
            }
        }
    }

    /// Stops reading after the read in progress; returns the messages still in flight (data
    /// the camera delivered: they must reach the run) and the thread's CPU seconds. The
    /// accumulator keeps what was summed since the last increment.
    pub(super) fn stop(self) -> (Vec<Message>, Option<f64>) {
        self.stop.store(true, Ordering::SeqCst);
        let left: Vec<Message> = self.messages.iter().collect();
        let cpu = self.thread.join().unwrap_or_else(|_| {
            tracing::error!(message = "The ingest thread panicked.");
            None
        });
        (left, cpu)
    }
}

/// The ingest thread's loop.
fn run(
    camera: &mut dyn SpadCamera,
    acc: &mut Accumulator,
    plan: Plan,
    stop: &AtomicBool,
    counters: &Counters,
    tx: &SyncSender<Message>,
) {
    let mut batch = FrameBatch::with_capacity(plan.batch);
    let mut last_increment = Instant::now();
    let mut timeouts = 0u32;
    while !stop.load(Ordering::SeqCst) {
        match camera.read_frames(&mut batch, plan.batch, plan.read_timeout) {
            Ok(_) => {
                timeouts = 0;
                let arrived = Instant::now();
                acc.oldest_unposted.get_or_insert(arrived);
                acc.newest_frame = Some(arrived);
                for f in batch.iter() {
                    if let Some(gap) = acc.add(f, plan.mode, plan.rows) {
                        if tx.send(Message::Gap(gap)).is_err() {
                            return;
                        }
                    }
                }
                counters.frames.store(acc.frames, Ordering::SeqCst);
                counters.photons.store(acc.photons, Ordering::SeqCst);
                counters.outside.store(acc.outside, Ordering::SeqCst);
                counters.dropped.store(acc.dropped, Ordering::SeqCst);
                counters.detections.store(acc.detections, Ordering::SeqCst);
            }
            Err(DeviceError::Timeout { .. }) if timeouts < plan.max_timeouts => timeouts += 1,
            Err(e) => {
                let _ = tx.send(Message::Failed(e));
                return;
            }
        }
        if last_increment.elapsed() >= plan.increment_interval || acc.photons_full() {
            last_increment = Instant::now();
            if let Some(m) = increment(acc) {
                if tx.send(m).is_err() {
                    return;
                }
            }
        }
        if plan.photon_target.is_some_and(|t| acc.photons >= t)
            || plan.max_detections.is_some_and(|m| acc.detections >= m)
        {
            return;
        }
    }
}

/// Takes the pending increment with the cumulative histogram after it.
fn increment(acc: &mut Accumulator) -> Option<Message> {
    let (inc, photons) = acc.take()?;
    let cumulative = Cumulative {
        histogram: Arc::new(acc.cumulative.clone()),
        photons: acc.photons,
        posted: Instant::now(),
        oldest_frame: acc.oldest_unposted.take(),
        newest_frame: acc.newest_frame,
    };
    Some(Message::Increment(inc, photons, cumulative))
}
