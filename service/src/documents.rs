//! The live Bluesky document stream behind `GET /api/documents`: every event-model document
//! the engine writes to a run's or scan's `documents.jsonl`, as server-sent events
//! `event: <name>` / `data: <doc JSON>`.
//!
//! The engine hands each document to a [`DocumentSink`] on its own thread; the hub sends it on
//! a tokio broadcast channel (never blocking the device thread) and keeps the current run's
//! opening documents (`start`, `descriptor`, `stream_resource`, at most [`KEEP`]) so that a
//! client that connects mid-run gets them first, each document exactly once. A client that
//! falls more than [`CAPACITY`] documents behind gets an `event: lagged` with the number it
//! missed (the file is the complete record), and goes on from the newest.

use std::sync::{Arc, Mutex};

use allphotons_runstore::documents::{Document, DocumentSink};
use tokio::sync::broadcast;

/// Documents buffered per client before it lags.
pub const CAPACITY: usize = 1024;
/// Opening documents of the current run kept for clients that connect later.
pub const KEEP: usize = 256;

/// The documents of the current run so far (its opening ones) and the live channel.
#[derive(Debug, Clone)]
pub struct DocumentHub {
    inner: Arc<Mutex<Opening>>,
    tx: broadcast::Sender<Arc<Document>>,
}

#[derive(Debug, Default)]
struct Opening {
    docs: Vec<Arc<Document>>,
}

impl Default for DocumentHub {
    fn default() -> Self {
        Self {
            inner: Arc::default(),
            tx: broadcast::channel(CAPACITY).0,
        }
    }
}

impl DocumentHub {
    /// The sink the engine writes through.
    pub fn sink(&self) -> DocumentSink {
        let hub = self.clone();
        DocumentSink::new(move |d| hub.publish(d))
    }

    fn publish(&self, d: &Document) {
        let d = Arc::new(d.clone());
        let mut opening = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        match d.name {
            "start" => {
                opening.docs.clear();
                opening.docs.push(Arc::clone(&d));
            }
            "descriptor" | "stream_resource" if opening.docs.len() < KEEP => {
                opening.docs.push(Arc::clone(&d));
            }
            "stop" => opening.docs.clear(),
            _ => {}
        }
        // Sent under the lock: a subscriber sees a document either in the opening or live.
        let _ = self.tx.send(d);
    }

    /// The running run's opening documents and a receiver for everything after them.
    pub fn subscribe(&self) -> (Vec<Arc<Document>>, broadcast::Receiver<Arc<Document>>) {
        let opening = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        (opening.docs.clone(), self.tx.subscribe())
    }
}
