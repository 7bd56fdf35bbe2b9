//! The framed, checksummed records of `records.log` and the reader that validates them.
//!
//! One record on disk is
//!
//! ```text
//! magic "APR1" (4 bytes) | kind u16 LE | payload length u32 LE | payload | CRC-32 u32 LE
//! ```
//!
//! The payload is the kind's struct in MessagePack (`rmp-serde`, named fields); the CRC-32
//! (IEEE, as zlib) covers everything before it, header included, so a flipped byte anywhere in a
//! record is caught. The reader ([`scan`]) validates every record in order. At a record that is
//! incomplete or corrupt it resynchronises: it searches for the next offset holding the magic
//! where a whole record (length bound, CRC-32, payload decode and shape) validates, and goes on
//! from there, so one damaged record costs that record and not the rest of the log. Each span
//! of bytes that holds no valid record is reported with its offset, length and why (a
//! [`Damage`]); an incomplete last record, the normal result of a crash mid-write, is reported
//! apart as the torn tail (issue 13).
//!
//! A histogram record's declared shape is bounded by [`MAX_ARRAY_ELEMENTS`] cells and must
//! agree with its counts before anything of that shape is allocated.

use std::io::Read;

use allphotons_config::limits::{
    MAX_ARRAY_ELEMENTS, MAX_RECORD_PAYLOAD_BYTES, MAX_RESYNC_CHECKED_BYTES,
};
use serde::{Deserialize, Serialize};

use super::manifest::RunState;

/// The four bytes every record starts with.
pub const MAGIC: [u8; 4] = *b"APR1";
/// Magic, kind and payload length.
pub const HEADER_LEN: usize = 10;
/// The CRC-32 after the payload.
pub const TRAILER_LEN: usize = 4;
/// The largest payload accepted (64 MiB); a larger length field is corruption.
pub const MAX_PAYLOAD: u32 = MAX_RECORD_PAYLOAD_BYTES;

/// One entry of a run's log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub enum Record {
    /// Photons added to the run's histogram.
    Histogram(HistogramIncrement),
    /// Frames the device counter says were lost.
    FrameGap(FrameGap),
    /// The run changed state.
    State(StateChange),
    /// Where the stage was (scans).
    Stage(StagePosition),
    /// A tag localization at a scan point.
    Localization(LocalizationResult),
    /// Every detection of some frames, kept beside their histogram increment (photon mode).
    Photons(PhotonBatch),
}

/// Every detection of some frames (photon mode): one entry per photon, in frame order, the
/// frames of the histogram increment appended right after it. A detection of the 32 x 32 SPAD
/// camera is (frame, pixel, TDC code): each pixel holds at most one photon per frame. The
/// columns are parallel arrays (MessagePack packs the small integers of each into one to three
/// bytes, about 8 bytes per photon on disk).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PhotonBatch {
    /// Device frame counter of the first frame included (the increment's `first_frame`).
    pub first_frame: u64,
    /// Number of frames included.
    pub frames: u64,
    /// Sensor rows.
    pub rows: u32,
    /// Sensor columns.
    pub cols: u32,
    /// TDC codes the camera has (every code is below it).
    pub codes: u32,
    /// Each photon's frame, as the frame counter's distance from `first_frame` (a dropped
    /// frame leaves a gap in it).
    pub frame: Vec<u32>,
    /// Each photon's pixel, `row * cols + col`.
    pub pixel: Vec<u16>,
    /// Each photon's TDC code as the camera gave it (reverse start-stop; 0 is never a photon).
    pub code: Vec<u16>,
    /// The marker flags of each photon's frame (the footer's scanner-status word).
    pub flags: Vec<u16>,
}

impl PhotonBatch {
    /// Photons in the batch.
    pub fn len(&self) -> usize {
        self.pixel.len()
    }

    /// Whether the batch holds no photon.
    pub fn is_empty(&self) -> bool {
        self.pixel.is_empty()
    }

    /// Checks that the columns agree and every value fits the sensor and the TDC.
    pub fn check(&self) -> Result<(), RecordError> {
        let bad = |problem: String| RecordError::BadPhotons { problem };
        let n = self.pixel.len();
        if self.frame.len() != n || self.code.len() != n || self.flags.len() != n {
            return Err(bad(format!(
                "{n} pixels but {} frames, {} codes and {} flags",
                self.frame.len(),
                self.code.len(),
                self.flags.len()
            )));
        }
        let pixels = u64::from(self.rows) * u64::from(self.cols);
        if pixels == 0 || pixels > 1 << 16 || self.codes == 0 || self.codes > 1 << 16 {
            return Err(bad(format!(
                "a {} x {} sensor with {} TDC codes (1 to 65536 pixels and codes)",
                self.rows, self.cols, self.codes
            )));
        }
        if let Some(i) = (0..n).find(|&i| u64::from(self.pixel[i]) >= pixels) {
            return Err(bad(format!(
                "photon {i}: pixel {} is not below {pixels}",
                self.pixel[i]
            )));
        }
        if let Some(i) =
            (0..n).find(|&i| self.code[i] == 0 || u32::from(self.code[i]) >= self.codes)
        {
            return Err(bad(format!(
                "photon {i}: TDC code {} is not in 1..{}",
                self.code[i], self.codes
            )));
        }
        if let Some(i) = (1..n).find(|&i| self.frame[i] < self.frame[i - 1]) {
            return Err(bad(format!(
                "photon {i}: frame {} comes after frame {}",
                self.frame[i],
                self.frame[i - 1]
            )));
        }
        Ok(())
    }
}

/// Counts added to the (rows, columns, bins) histogram by one or more frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HistogramIncrement {
    /// Device frame counter of the first frame included.
    pub first_frame: u64,
    /// Number of frames included.
    pub frames: u64,
    /// Rows (y).
    pub rows: u32,
    /// Columns (x).
    pub cols: u32,
    /// Time bins (t).
    pub bins: u32,
    /// The counts, indexed row-major over (row, column, bin).
    pub counts: Counts,
}

/// Histogram counts, dense or as (flat index, count) pairs.
/// Exhaustive on purpose: a new layout is a new record format, and every reader must handle it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Counts {
    /// Every cell, `rows * cols * bins` values.
    Dense(Vec<u32>),
    /// Only non-empty cells; indices are flat row-major and may repeat (they add).
    Sparse(Vec<(u32, u32)>),
}

/// The frame counter jumped: `missing` frames after `after_frame` never arrived.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameGap {
    /// The last frame counter value received before the gap.
    pub after_frame: u64,
    /// How many frames were lost.
    pub missing: u64,
}

/// A state transition of the run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct StateChange {
    /// The new state.
    pub state: RunState,
    /// When, milliseconds since the Unix epoch.
    pub unix_ms: u64,
    /// Why, for aborted and failed runs.
    pub reason: Option<String>,
}

/// A stage position report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StagePosition {
    /// The scan point index, if part of a scan.
    pub point: Option<u32>,
    /// Stage x, mm.
    pub x_mm: f64,
    /// Stage z, mm.
    pub z_mm: f64,
    /// When, milliseconds since the Unix epoch.
    pub unix_ms: u64,
}

/// The tags found at one scan point.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LocalizationResult {
    /// The scan point index, if part of a scan.
    pub point: Option<u32>,
    /// The estimated tags.
    pub tags: Vec<TagEstimate>,
}

/// One estimated tag.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TagEstimate {
    /// Position, metres.
    pub position_m: [f64; 3],
    /// Radiant intensity, arbitrary units.
    pub intensity: f64,
    /// One-sigma uncertainty per axis, metres, when known.
    pub uncertainty_m: Option<[f64; 3]>,
}

/// A record that cannot be written as given.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum RecordError {
    /// A histogram increment whose counts do not fit its shape.
    #[error("histogram increment of shape ({rows}, {cols}, {bins}): {problem}")]
    BadShape {
        /// Rows.
        rows: u32,
        /// Columns.
        cols: u32,
        /// Bins.
        bins: u32,
        /// What does not fit.
        problem: String,
    },
    /// A photon batch whose columns disagree or hold values outside the sensor or the TDC.
    #[error("photon batch: {problem}")]
    BadPhotons {
        /// What does not fit.
        problem: String,
    },
    /// The encoded payload exceeds [`MAX_PAYLOAD`].
    #[error("record payload of {0} bytes exceeds the 64 MiB limit; send smaller increments")]
    TooLarge(usize),
    /// MessagePack encoding failed.
    #[error("cannot encode record: {0}")]
    Encode(String),
}

impl HistogramIncrement {
    /// Number of cells, `rows * cols * bins`.
    pub fn cells(&self) -> u64 {
        u64::from(self.rows) * u64::from(self.cols) * u64::from(self.bins)
    }

    /// Total photons in this increment.
    pub fn photons(&self) -> u64 {
        match &self.counts {
            Counts::Dense(v) => v.iter().map(|&c| u64::from(c)).sum(),
            Counts::Sparse(v) => v.iter().map(|&(_, c)| u64::from(c)).sum(),
        }
    }

    /// Checks that the counts fit the shape.
    pub fn check(&self) -> Result<(), RecordError> {
        let bad = |problem: String| RecordError::BadShape {
            rows: self.rows,
            cols: self.cols,
            bins: self.bins,
            problem,
        };
        let cells = self.cells();
        if cells == 0 {
            return Err(bad("every axis must be at least 1".to_owned()));
        }
        if cells > MAX_ARRAY_ELEMENTS as u64 {
            return Err(bad(format!(
                "{cells} cells, more than the {MAX_ARRAY_ELEMENTS} a histogram may have"
            )));
        }
        match &self.counts {
            Counts::Dense(v) if v.len() as u64 != cells => {
                Err(bad(format!("{} dense counts, expected {cells}", v.len())))
            }
            Counts::Sparse(v) => match v.iter().find(|&&(i, _)| u64::from(i) >= cells) {
                Some(&(i, _)) => Err(bad(format!("sparse index {i} is not below {cells}"))),
                None => Ok(()),
            },
            Counts::Dense(_) => Ok(()),
        }
    }

    /// Adds the counts into `flat`, a row-major buffer of [`Self::cells`] values.
    ///
    /// # Panics
    /// If `flat` is shorter than the increment's cells (call [`Self::check`] first).
    pub fn add_into(&self, flat: &mut [f64]) {
        match &self.counts {
            Counts::Dense(v) => {
                for (f, &c) in flat.iter_mut().zip(v) {
                    *f += f64::from(c);
                }
            }
            Counts::Sparse(v) => {
                for &(i, c) in v {
                    flat[i as usize] += f64::from(c);
                }
            }
        }
    }
}

impl Record {
    /// The kind code in the header.
    pub fn kind(&self) -> u16 {
        match self {
            Record::Histogram(_) => 1,
            Record::FrameGap(_) => 2,
            Record::State(_) => 3,
            Record::Stage(_) => 4,
            Record::Localization(_) => 5,
            Record::Photons(_) => 6,
        }
    }

    /// Checks the record's own consistency (histogram shapes).
    pub fn check(&self) -> Result<(), RecordError> {
        match self {
            Record::Histogram(h) => h.check(),
            Record::Photons(p) => p.check(),
            _ => Ok(()),
        }
    }

    /// Appends the framed record to `out`.
    pub fn encode_into(&self, out: &mut Vec<u8>) -> Result<(), RecordError> {
        self.check()?;
        let payload = match self {
            Record::Histogram(r) => rmp_serde::to_vec_named(r),
            Record::FrameGap(r) => rmp_serde::to_vec_named(r),
            Record::State(r) => rmp_serde::to_vec_named(r),
            Record::Stage(r) => rmp_serde::to_vec_named(r),
            Record::Localization(r) => rmp_serde::to_vec_named(r),
            Record::Photons(r) => rmp_serde::to_vec_named(r),
        }
        .map_err(|e| RecordError::Encode(e.to_string()))?;
        let len = u32::try_from(payload.len())
            .ok()
            .filter(|&l| l <= MAX_PAYLOAD)
            .ok_or(RecordError::TooLarge(payload.len()))?;
        let start = out.len();
        out.extend_from_slice(&MAGIC);
        out.extend_from_slice(&self.kind().to_le_bytes());
        out.extend_from_slice(&len.to_le_bytes());
        out.extend_from_slice(&payload);
        let crc = crc32fast::hash(&out[start..]);
        out.extend_from_slice(&crc.to_le_bytes());
        Ok(())
    }

    /// The framed record as bytes.
    #[cfg(test)]
    pub fn encode(&self) -> Result<Vec<u8>, RecordError> {
        let mut out = Vec::new();
        self.encode_into(&mut out)?;
        Ok(out)
    }

    fn decode(kind: u16, payload: &[u8]) -> Result<Record, String> {
        let e = |e: rmp_serde::decode::Error| e.to_string();
        let record = match kind {
            1 => Record::Histogram(rmp_serde::from_slice(payload).map_err(e)?),
            2 => Record::FrameGap(rmp_serde::from_slice(payload).map_err(e)?),
            3 => Record::State(rmp_serde::from_slice(payload).map_err(e)?),
            4 => Record::Stage(rmp_serde::from_slice(payload).map_err(e)?),
            5 => Record::Localization(rmp_serde::from_slice(payload).map_err(e)?),
            6 => Record::Photons(rmp_serde::from_slice(payload).map_err(e)?),
            other => return Err(format!("unknown record kind {other}")),
        };
        record.check().map_err(|e| e.to_string())?;
        Ok(record)
    }
}

/// Why bytes of the log are not a valid record.
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub enum StopReason {
    /// The record needs more bytes than the log holds after its start (a write torn by a
    /// crash when it is the last thing in the log).
    Torn {
        /// Bytes the record needs (header, or header + payload + CRC).
        needed: u64,
        /// Bytes present from its start to the end of the log.
        available: u64,
    },
    /// The record does not start with the magic bytes.
    BadMagic,
    /// The length field exceeds [`MAX_PAYLOAD`].
    BadLength(u32),
    /// The stored CRC-32 does not match the bytes.
    Checksum {
        /// CRC-32 stored in the record.
        stored: u32,
        /// CRC-32 computed over the record.
        computed: u32,
    },
    /// The checksum matches but the payload is not a valid record of its kind.
    Decode(String),
}

impl std::fmt::Display for StopReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StopReason::Torn { needed, available } => {
                write!(f, "is torn: needs {needed} bytes, {available} present")
            }
            StopReason::BadMagic => write!(f, "has no record magic"),
            StopReason::BadLength(len) => {
                write!(f, "claims a {len}-byte payload, above the limit")
            }
            StopReason::Checksum { stored, computed } => write!(
                f,
                "fails its checksum (stored {stored:08x}, computed {computed:08x})"
            ),
            StopReason::Decode(why) => write!(f, "does not decode: {why}"),
        }
    }
}

/// A span of the log that holds no valid record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Damage {
    /// Byte offset where the span starts (where a record was expected).
    pub offset: u64,
    /// Bytes in the span, none of them accepted.
    pub length: u64,
    /// Index the next accepted record gets (the number of records accepted before the span).
    pub index: u64,
    /// Why the bytes at its start are not a record.
    pub reason: StopReason,
    /// The record kind named by the span's first header, when its magic is intact.
    pub kind: Option<u16>,
}

impl Damage {
    /// What the span probably held, for messages.
    pub fn lost(&self) -> &'static str {
        match self.kind {
            Some(1) => "a histogram increment (its photons are lost)",
            Some(2) => "a frame-gap record",
            Some(3) => "a state change",
            Some(4) => "a stage position",
            Some(5) => "a localization result",
            Some(6) => "a photon batch (its detections are lost; the histogram keeps them)",
            _ => "records of unknown kind",
        }
    }
}

impl std::fmt::Display for Damage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "bytes {}..{} ({} bytes) before record {}: the record at byte {} {}; lost: {}",
            self.offset,
            self.offset + self.length,
            self.length,
            self.index,
            self.offset,
            self.reason,
            self.lost()
        )
    }
}

/// What a scan of a log found.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ScanReport {
    /// Records accepted.
    pub records: u64,
    /// Bytes of the accepted records.
    pub valid_bytes: u64,
    /// Bytes in the log.
    pub total_bytes: u64,
    /// Spans in the log, before its end or before a later valid record, that hold no valid
    /// record: damage, not the expected result of a crash.
    pub damaged: Vec<Damage>,
    /// An incomplete last record with nothing valid after it: the expected result of a crash
    /// mid-write.
    pub torn_tail: Option<Damage>,
}

impl ScanReport {
    /// Bytes not accepted as records (damaged spans and the torn tail).
    pub fn discarded_bytes(&self) -> u64 {
        self.total_bytes - self.valid_bytes
    }

    /// Bytes in damaged spans (not counting a torn tail).
    pub fn damaged_bytes(&self) -> u64 {
        self.damaged.iter().map(|d| d.length).sum()
    }

    /// Whether the log holds damage beyond a torn tail.
    pub fn is_damaged(&self) -> bool {
        !self.damaged.is_empty()
    }

    /// One line on what was not accepted, if anything: the damaged spans, then the torn tail.
    pub fn summary(&self) -> Option<String> {
        let mut parts = Vec::new();
        if !self.damaged.is_empty() {
            let shown: Vec<String> = self
                .damaged
                .iter()
                .take(3)
                .map(ToString::to_string)
                .collect();
            let more = self.damaged.len().saturating_sub(3);
            parts.push(format!(
                "log damaged: {} span(s), {} bytes: {}{}",
                self.damaged.len(),
                self.damaged_bytes(),
                shown.join("; "),
                if more > 0 {
                    format!("; and {more} more")
                } else {
                    String::new()
                }
            ));
        }
        if let Some(t) = &self.torn_tail {
            parts.push(format!(
                "torn tail: the last record at byte {} {} ({} bytes discarded)",
                t.offset, t.reason, t.length
            ));
        }
        (!parts.is_empty()).then(|| parts.join("; "))
    }
}

/// A sliding window over the input: the bytes from file offset `start` on, read on demand.
struct Window<R> {
    input: R,
    buf: Vec<u8>,
    start: u64,
    eof: bool,
}

impl<R: Read> Window<R> {
    /// Reads until the window reaches file offset `end` or the input ends.
    fn fill_to(&mut self, end: u64) -> std::io::Result<()> {
        let mut chunk = [0u8; 64 << 10];
        while !self.eof && self.start + (self.buf.len() as u64) < end {
            match self.input.read(&mut chunk) {
                Ok(0) => self.eof = true,
                Ok(n) => self.buf.extend_from_slice(&chunk[..n]),
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
        Ok(())
    }

    /// The bytes from `offset` to the end of the window.
    fn at(&self, offset: u64) -> &[u8] {
        let at = (offset - self.start) as usize;
        self.buf.get(at..).unwrap_or(&[])
    }

    /// The offset of the end of the input, read through without keeping it.
    fn end(&mut self) -> std::io::Result<u64> {
        let rest = std::io::copy(&mut self.input, &mut std::io::sink())?;
        Ok(self.start + self.buf.len() as u64 + rest)
    }

    /// Forgets the bytes before `offset`.
    fn drop_before(&mut self, offset: u64) {
        let at = ((offset - self.start) as usize).min(self.buf.len());
        if at > 0 && at >= self.buf.len() / 2 {
            self.buf.drain(..at);
            self.start += at as u64;
        }
    }

    /// The first offset at or after `offset` where the magic starts, reading on as needed;
    /// `None` when the input ends first.
    fn find_magic(&mut self, mut offset: u64) -> std::io::Result<Option<u64>> {
        loop {
            self.fill_to(offset + (64 << 10))?;
            let window = self.at(offset);
            if let Some(at) = window.windows(MAGIC.len()).position(|w| w == MAGIC) {
                return Ok(Some(offset + at as u64));
            }
            if self.eof {
                return Ok(None);
            }
            // Keep the last three bytes: the magic may straddle the chunk boundary.
            offset += window.len().saturating_sub(MAGIC.len() - 1) as u64;
            self.drop_before(offset);
        }
    }
}

/// What the bytes at one offset are.
enum Parsed {
    /// The end of the log.
    End,
    /// A valid record of this many bytes.
    Record(Record, u64),
    /// Not a record; `skip` is its length when its frame is trustworthy (the CRC matched).
    Bad {
        reason: StopReason,
        kind: Option<u16>,
        skip: Option<u64>,
    },
}

/// Parses the record at `offset`; `checked` counts the bytes checksummed.
fn parse_at<R: Read>(w: &mut Window<R>, offset: u64, checked: &mut u64) -> std::io::Result<Parsed> {
    w.fill_to(offset + HEADER_LEN as u64)?;
    let head = w.at(offset);
    if head.is_empty() {
        return Ok(Parsed::End);
    }
    let bad = |reason, kind| Parsed::Bad {
        reason,
        kind,
        skip: None,
    };
    let prefix = head.len().min(MAGIC.len());
    if head[..prefix] != MAGIC[..prefix] {
        return Ok(bad(StopReason::BadMagic, None));
    }
    if head.len() < HEADER_LEN {
        let available = head.len() as u64;
        return Ok(bad(
            StopReason::Torn {
                needed: HEADER_LEN as u64,
                available,
            },
            None,
        ));
    }
    let kind = u16::from_le_bytes([head[4], head[5]]);
    let len = u32::from_le_bytes([head[6], head[7], head[8], head[9]]);
    if len > MAX_PAYLOAD {
        return Ok(bad(StopReason::BadLength(len), Some(kind)));
    }
    let total = (HEADER_LEN + len as usize + TRAILER_LEN) as u64;
    // The window grows only as far as the log really holds bytes.
    w.fill_to(offset + total)?;
    let bytes = w.at(offset);
    if (bytes.len() as u64) < total {
        let available = bytes.len() as u64;
        return Ok(bad(
            StopReason::Torn {
                needed: total,
                available,
            },
            Some(kind),
        ));
    }
    let crc_at = HEADER_LEN + len as usize;
    let stored = u32::from_le_bytes(
        bytes[crc_at..crc_at + TRAILER_LEN]
            .try_into()
            .expect("the trailer is 4 bytes"),
    );
    *checked += crc_at as u64;
    let computed = crc32fast::hash(&bytes[..crc_at]);
    if stored != computed {
        return Ok(bad(StopReason::Checksum { stored, computed }, Some(kind)));
    }
    Ok(match Record::decode(kind, &bytes[HEADER_LEN..crc_at]) {
        Ok(record) => Parsed::Record(record, total),
        Err(why) => Parsed::Bad {
            reason: StopReason::Decode(why),
            kind: Some(kind),
            skip: Some(total),
        },
    })
}

/// Reads and validates records from `input`, calling `each(record)` for every valid one in
/// order.
///
/// Only records whose every byte has been validated reach `each`. After bytes that are not a
/// valid record the reader searches for the next offset where the magic starts a record that
/// validates whole, and reports the span in between as a [`Damage`]; a span that reaches the
/// end of the log and starts with a record that needs more bytes than are left is the torn
/// tail instead. The search checksums at most [`MAX_RESYNC_CHECKED_BYTES`]; past that the rest
/// of the log is one damaged span.
pub fn scan(input: impl Read, mut each: impl FnMut(Record)) -> std::io::Result<ScanReport> {
    let mut w = Window {
        input,
        buf: Vec::new(),
        start: 0,
        eof: false,
    };
    let mut report = ScanReport::default();
    let mut offset = 0u64;
    // The damaged span being crossed: its start, index, reason and kind.
    let mut open: Option<(u64, u64, StopReason, Option<u16>)> = None;
    // Bytes checksummed while resynchronising.
    let mut resync_checked = 0u64;
    let mut ordinary_checked = 0u64;
    loop {
        let checked = if open.is_some() {
            &mut resync_checked
        } else {
            &mut ordinary_checked
        };
        match parse_at(&mut w, offset, checked)? {
            Parsed::End => break,
            Parsed::Record(record, len) => {
                if let Some((start, index, reason, kind)) = open.take() {
                    report.damaged.push(Damage {
                        offset: start,
                        length: offset - start,
                        index,
                        reason,
                        kind,
                    });
                }
                each(record);
                report.records += 1;
                report.valid_bytes += len;
                offset += len;
            }
            Parsed::Bad { reason, kind, skip } => {
                if open.is_none() {
                    open = Some((offset, report.records, reason, kind));
                }
                let next = match skip {
                    Some(len) => Some(offset + len),
                    None if resync_checked > MAX_RESYNC_CHECKED_BYTES => None,
                    None => w.find_magic(offset + 1)?,
                };
                match next {
                    Some(next) => offset = next,
                    // Nothing valid follows: the span runs to the end of the log.
                    None => break,
                }
            }
        }
        w.drop_before(offset);
    }
    // Count what is left without interpreting it (nothing, unless the search gave up).
    report.total_bytes = w.end()?.max(offset);
    if let Some((start, index, reason, kind)) = open {
        let damage = Damage {
            offset: start,
            length: report.total_bytes - start,
            index,
            reason,
            kind,
        };
        if matches!(damage.reason, StopReason::Torn { .. }) {
            report.torn_tail = Some(damage);
        } else {
            report.damaged.push(damage);
        }
    }
    Ok(report)
}

/// Scans a byte slice, returning the valid records and the report.
#[cfg(test)]
pub fn scan_bytes(bytes: &[u8]) -> (Vec<Record>, ScanReport) {
    let mut records = Vec::new();
    let report = scan(bytes, |r| records.push(r)).expect("reading a slice cannot fail");
    (records, report)
}
