//! The camera reader: one thread per acquisition that reads frame batches from the camera
//! while the session thread sums the previous ones (one task per device, STYLE.md), so reading
//! (USB decode, or the simulated camera's photon draws) and histogramming run on two cores.
//!
//! Batches travel over a bounded channel of [`POOL`] slots and come back empty over a second
//! one: the ingest path allocates nothing per frame, and when the session falls behind the
//! reader waits for a free batch instead of queueing without bound (a real camera then
//! overruns its own buffer, which its frame counter reports as dropped frames: counted, never
//! silent). Device errors travel in order with the data; a fatal one ends the reader.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender};
use std::sync::Arc;
use std::thread::{Scope, ScopedJoinHandle};
use std::time::{Duration, Instant};

use allphotons_drivers::codec::spad::FrameBatch;
use allphotons_drivers::device::SpadCamera;
use allphotons_drivers::Error as DeviceError;

/// Batches in flight between reader and session.
pub(super) const POOL: usize = 8;

/// Frames read together, and when the read returned.
#[derive(Debug)]
pub(super) struct Batch {
    pub(super) frames: FrameBatch,
    pub(super) arrived: Instant,
}

type Message = Result<Batch, DeviceError>;

/// The session's end of a running reader.
pub(super) struct Reader<'scope> {
    full: Receiver<Message>,
    free: SyncSender<FrameBatch>,
    stop: Arc<AtomicBool>,
    thread: ScopedJoinHandle<'scope, Option<f64>>,
}

impl<'scope> Reader<'scope> {
    /// Starts reading `camera` (already streaming) in batches of up to `batch` frames, each
    /// read waiting at most `timeout`.
    pub(super) fn start<'env>(
        scope: &'scope Scope<'scope, 'env>,
        camera: &'scope mut dyn SpadCamera,
        batch: usize,
        timeout: Duration,
    ) -> Self {
        let (full_tx, full) = sync_channel(POOL);
        let (free, free_rx) = sync_channel(POOL);
        for _ in 0..POOL {
            free.send(FrameBatch::with_capacity(batch))
                .expect("the pool channel has POOL slots");
        }
        let stop = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&stop);
        let thread = std::thread::Builder::new()
            .name("camera-reader".into())
            .spawn_scoped(scope, move || {
                let start = super::cpu::thread_cpu_s();
                read(camera, batch, timeout, &flag, &free_rx, &full_tx);
                super::cpu::since(start)
            })
            .expect("the OS can start a thread");
        Reader {
            full,
            free,
            stop,
            thread,
        }
    }

    /// The next batch or device error, waiting at most `wait`; None if none came (or the
    /// reader has ended).
    pub(super) fn next(&self, wait: Duration) -> Option<Message> {
        match self.full.recv_timeout(wait) {
            Ok(m) => Some(m),
            Err(RecvTimeoutError::Timeout) => None,
            Err(RecvTimeoutError::Disconnected) => Some(Err(DeviceError::Disconnected {
                reason: "the camera reader ended".into(),
            })),
        }
    }

    /// Hands an emptied batch back for reuse.
    pub(super) fn recycle(&self, batch: Batch) {
        // The pool channel has room for every batch there is; a full one cannot happen.
        let _ = self.free.try_send(batch.frames);
    }

    /// Stops the reader (after its read in progress) and returns the batches it had already
    /// read (frames the camera delivered are data) and the reader thread's CPU seconds.
    pub(super) fn stop(self) -> (Vec<Batch>, Option<f64>) {
        self.stop.store(true, Ordering::SeqCst);
        // Keep the free channel open while draining so a reader waiting for a batch wakes.
        let mut left = Vec::new();
        while let Ok(m) = self.full.recv() {
            if let Ok(b) = m {
                left.push(b);
            }
        }
        let cpu = self.thread.join().unwrap_or_else(|_| {
            tracing::error!(message = "The camera reader panicked.");
            None
        });
        (left, cpu)
    }
}

/// The reader thread's loop.
fn read(
    camera: &mut dyn SpadCamera,
    batch: usize,
    timeout: Duration,
    stop: &AtomicBool,
    free: &Receiver<FrameBatch>,
    full: &SyncSender<Message>,
) {
    let mut spare: Option<FrameBatch> = None;
    while !stop.load(Ordering::SeqCst) {
        let mut frames = match spare.take() {
            Some(b) => b,
            None => match free.recv_timeout(Duration::from_millis(10)) {
                Ok(b) => b,
                Err(RecvTimeoutError::Timeout) => continue,
                Err(RecvTimeoutError::Disconnected) => return,
            },
        };
        let message = match camera.read_frames(&mut frames, batch, timeout) {
            Ok(_) => Ok(Batch {
                frames,
                arrived: Instant::now(),
            }),
            Err(e) => {
                spare = Some(frames);
                Err(e)
            }
        };
        let fatal = matches!(&message, Err(e) if !matches!(e, DeviceError::Timeout { .. }));
        if full.send(message).is_err() || fatal {
            return;
        }
    }
}
