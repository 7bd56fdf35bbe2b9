//! Sans-IO protocol codecs and the one generic [`transact`] that does I/O.
//!
//! Each protocol area has a file: a [`Framer`] that cuts a byte stream into frames, and
//! [`Command`]s that encode a request and decode the frame answering it. Codecs never touch a
//! link; they are tested with plain byte slices.

pub mod apt;
pub mod interbus;
pub mod lmm5;
pub mod spad;
pub mod zaber;

use std::time::{Duration, Instant};

use crate::error::{Error, Result};
use crate::link::SerialLink;

/// Where the next frame lies in a receive buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scan {
    /// A complete frame occupies `buf[start..end]`; bytes before `start` are line noise.
    Frame {
        /// First byte of the frame.
        start: usize,
        /// One past its last byte.
        end: usize,
    },
    /// No complete frame yet; the first `discard` bytes can never start one and may be dropped.
    Incomplete {
        /// Bytes that can be dropped.
        discard: usize,
    },
}

/// Cuts a byte stream into frames.
pub trait Framer {
    /// Finds the first complete frame in `buf`.
    fn scan(buf: &[u8]) -> Scan;
}

/// Why a frame does not answer a command.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum DecodeError {
    /// A well-formed frame that answers something else (another address, an unsolicited
    /// message): keep waiting without resending.
    Unrelated,
    /// Damaged in transit (bad CRC, bad escape): resend.
    Corrupt(Error),
    /// The device reported busy or that it saw a CRC error in our request: resend.
    Retry(Error),
    /// A definite answer that is an error (NACK, rejection, nonsense): give up.
    Fatal(Error),
}

/// A request with its reply decoder.
pub trait Command {
    /// The frame format replies arrive in.
    type Framer: Framer;
    /// What a successful reply decodes to.
    type Response;
    /// Appends the request's bytes to `buf`; returns how many were appended.
    fn encode(&self, buf: &mut Vec<u8>) -> Result<usize>;
    /// Decodes one frame (as cut by [`Command::Framer`]).
    fn decode(&self, frame: &[u8]) -> Result<Self::Response, DecodeError>;
}

/// How long to wait for a reply and how often to resend.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RetryPolicy {
    /// Wait per attempt.
    pub timeout: Duration,
    /// Attempts in all (at least 1).
    pub attempts: u32,
}

impl RetryPolicy {
    /// docs/protocols.md A.7 [I]: 50-100 ms per request, 3-10 resends (QMI resends up to 10 times
    /// after measuring ~1 lost reply per 250 requests [C]).
    pub const NKT: RetryPolicy = RetryPolicy {
        timeout: Duration::from_millis(100),
        attempts: 5,
    };
}

/// Received bytes not yet consumed, kept between transactions so an unsolicited frame split
/// across reads is not lost.
#[derive(Debug, Default)]
pub struct RxBuffer {
    buf: Vec<u8>,
}

impl RxBuffer {
    /// An empty buffer.
    pub fn new() -> Self {
        Self::default()
    }

    /// Appends received bytes.
    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    /// Drops everything buffered.
    pub fn clear(&mut self) {
        self.buf.clear();
    }

    /// Pops the next complete frame, if any.
    pub fn pop_frame<F: Framer>(&mut self) -> Option<Vec<u8>> {
        match F::scan(&self.buf) {
            Scan::Frame { start, end } => {
                let frame = self.buf[start..end].to_vec();
                self.buf.drain(..end);
                Some(frame)
            }
            Scan::Incomplete { discard } => {
                self.buf.drain(..discard);
                None
            }
        }
    }

    /// Reads once from `link` (waiting at most its timeout) and appends what came.
    /// Returns `Ok(false)` on a read timeout.
    pub fn fill(&mut self, link: &mut dyn SerialLink) -> Result<bool> {
        let mut chunk = [0u8; 512];
        match link.read(&mut chunk) {
            Ok(0) => Err(Error::Disconnected {
                reason: "end of stream".into(),
            }),
            Ok(n) => {
                self.buf.extend_from_slice(&chunk[..n]);
                Ok(true)
            }
            Err(e) => match Error::from(e) {
                Error::Timeout { .. } => Ok(false),
                other => Err(other),
            },
        }
    }
}

/// Reads frames until `accept` takes one or `timeout` passes; frames `accept` declines
/// (returns `None` for) go to `unsolicited`.
pub fn receive<F: Framer, T>(
    link: &mut dyn SerialLink,
    rx: &mut RxBuffer,
    timeout: Duration,
    mut accept: impl FnMut(&[u8]) -> Option<T>,
) -> Result<Option<T>> {
    let deadline = Instant::now() + timeout;
    loop {
        while let Some(frame) = rx.pop_frame::<F>() {
            if let Some(t) = accept(&frame) {
                return Ok(Some(t));
            }
        }
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Ok(None);
        }
        link.set_timeout(left)?;
        // A read timeout means the link waited all of `left`.
        if !rx.fill(link)? {
            return Ok(None);
        }
    }
}

/// Sends `cmd` and waits for its reply, resending on a missed reply, a corrupted reply or a
/// busy/CRC-error answer, as the public NKT drivers do (docs/protocols.md A.7).
///
/// Frames that decode as [`DecodeError::Unrelated`] are handed to `unsolicited` (an APT
/// move-completed message arriving during a status request, say) and waiting goes on.
/// After the last attempt the error is that attempt's: `Timeout`, `Busy` or the `Protocol`
/// error of a corrupted reply.
pub fn transact<C: Command>(
    link: &mut dyn SerialLink,
    rx: &mut RxBuffer,
    cmd: &C,
    policy: RetryPolicy,
    unsolicited: &mut dyn FnMut(&[u8]),
) -> Result<C::Response> {
    let mut out = Vec::new();
    cmd.encode(&mut out)?;
    let attempts = policy.attempts.max(1);
    let mut last = Error::Timeout {
        waited_ms: policy.timeout.as_millis() as u64,
        attempts,
    };
    for _ in 0..attempts {
        link.write_all(&out)?;
        link.flush()?;
        let mut outcome: Option<std::result::Result<C::Response, DecodeError>> = None;
        receive::<C::Framer, ()>(link, rx, policy.timeout, |frame| match cmd.decode(frame) {
            Err(DecodeError::Unrelated) => {
                unsolicited(frame);
                None
            }
            other => {
                outcome = Some(other);
                Some(())
            }
        })?;
        last = match outcome {
            Some(Ok(r)) => return Ok(r),
            Some(Err(DecodeError::Fatal(e))) => return Err(e),
            Some(Err(DecodeError::Retry(Error::Busy { .. }))) => Error::Busy { attempts },
            Some(Err(DecodeError::Retry(e) | DecodeError::Corrupt(e))) => e,
            Some(Err(DecodeError::Unrelated)) | None => Error::Timeout {
                waited_ms: policy.timeout.as_millis() as u64,
                attempts,
            },
        };
        rx.clear();
        link.clear_input()?;
    }
    Err(last)
}
