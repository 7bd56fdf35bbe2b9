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
//! record is caught. The reader ([`scan`]) validates every record in order and stops at the first
//! one that is incomplete or corrupt; nothing after that point is ever accepted, because a record
//! boundary past a damaged length field cannot be trusted.

use std::io::Read;

use serde::{Deserialize, Serialize};

use super::manifest::RunState;

/// The four bytes every record starts with.
pub const MAGIC: [u8; 4] = *b"APR1";
/// Magic, kind and payload length.
pub const HEADER_LEN: usize = 10;
/// The CRC-32 after the payload.
pub const TRAILER_LEN: usize = 4;
/// The largest payload accepted (64 MiB); a larger length field is corruption.
pub const MAX_PAYLOAD: u32 = 64 << 20;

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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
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
        }
    }

    /// Checks the record's own consistency (histogram shapes).
    pub fn check(&self) -> Result<(), RecordError> {
        match self {
            Record::Histogram(h) => h.check(),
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
            other => return Err(format!("unknown record kind {other}")),
        };
        record.check().map_err(|e| e.to_string())?;
        Ok(record)
    }
}

/// Why the reader stopped before the end of the log.
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub enum StopReason {
    /// The log ends inside a record (a write torn by a crash).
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

/// Where and why the reader stopped.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Stop {
    /// Byte offset of the record that was rejected.
    pub offset: u64,
    /// Index of that record (the number of records accepted before it).
    pub index: u64,
    /// Why.
    pub reason: StopReason,
}

impl Stop {
    /// Whether this is an incomplete last record, the expected result of a crash mid-write.
    pub fn is_torn_tail(&self) -> bool {
        matches!(self.reason, StopReason::Torn { .. })
    }
}

impl std::fmt::Display for Stop {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (offset, index) = (self.offset, self.index);
        match &self.reason {
            StopReason::Torn { needed, available } => write!(
                f,
                "record {index} at byte {offset} is torn: needs {needed} bytes, {available} present"
            ),
            StopReason::BadMagic => {
                write!(f, "record {index} at byte {offset} has no record magic")
            }
            StopReason::BadLength(len) => write!(
                f,
                "record {index} at byte {offset} claims a {len}-byte payload, above the limit"
            ),
            StopReason::Checksum { stored, computed } => write!(
                f,
                "record {index} at byte {offset} fails its checksum (stored {stored:08x}, \
                 computed {computed:08x})"
            ),
            StopReason::Decode(why) => {
                write!(f, "record {index} at byte {offset} does not decode: {why}")
            }
        }
    }
}

/// What a scan of a log found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ScanReport {
    /// Records accepted.
    pub records: u64,
    /// Bytes up to the end of the last accepted record.
    pub valid_bytes: u64,
    /// Bytes in the log.
    pub total_bytes: u64,
    /// Where and why the scan stopped early, if it did.
    pub stop: Option<Stop>,
}

impl ScanReport {
    /// Bytes after the last accepted record, never read as records.
    pub fn discarded_bytes(&self) -> u64 {
        self.total_bytes - self.valid_bytes
    }
}

/// Reads until `buf` is full or the input ends; returns the bytes read.
fn read_full(input: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut filled = 0;
    while filled < buf.len() {
        match input.read(&mut buf[filled..]) {
            Ok(0) => break,
            Ok(n) => filled += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(filled)
}

/// Reads and validates records from `input`, calling `each(record)` for every valid one in
/// order, and stops at the end or at the first incomplete or corrupt record.
///
/// Only records whose every byte has been validated reach `each`; the report says how many
/// bytes after the last of them were discarded and why.
pub fn scan(mut input: impl Read, mut each: impl FnMut(Record)) -> std::io::Result<ScanReport> {
    let mut offset = 0u64;
    let mut records = 0u64;
    let mut header = [0u8; HEADER_LEN];
    let mut record_bytes = Vec::new();
    let stop = loop {
        let got = read_full(&mut input, &mut header)?;
        if got == 0 {
            break None;
        }
        let stop = |reason| Stop {
            offset,
            index: records,
            reason,
        };
        if got < HEADER_LEN {
            break Some(stop(StopReason::Torn {
                needed: HEADER_LEN as u64,
                available: got as u64,
            }));
        }
        if header[..4] != MAGIC {
            // The rest of the file is counted as discarded below.
            break Some(stop(StopReason::BadMagic));
        }
        let kind = u16::from_le_bytes([header[4], header[5]]);
        let len = u32::from_le_bytes([header[6], header[7], header[8], header[9]]);
        if len > MAX_PAYLOAD {
            break Some(stop(StopReason::BadLength(len)));
        }
        let body = len as usize + TRAILER_LEN;
        record_bytes.clear();
        record_bytes.extend_from_slice(&header);
        record_bytes.resize(HEADER_LEN + body, 0);
        let got = read_full(&mut input, &mut record_bytes[HEADER_LEN..])?;
        if got < body {
            break Some(stop(StopReason::Torn {
                needed: (HEADER_LEN + body) as u64,
                available: (HEADER_LEN + got) as u64,
            }));
        }
        let crc_at = HEADER_LEN + len as usize;
        let stored = u32::from_le_bytes(
            record_bytes[crc_at..]
                .try_into()
                .expect("the trailer is 4 bytes"),
        );
        let computed = crc32fast::hash(&record_bytes[..crc_at]);
        if stored != computed {
            break Some(stop(StopReason::Checksum { stored, computed }));
        }
        match Record::decode(kind, &record_bytes[HEADER_LEN..crc_at]) {
            Ok(record) => each(record),
            Err(why) => break Some(stop(StopReason::Decode(why))),
        }
        offset += record_bytes.len() as u64;
        records += 1;
    };
    // Count what is left without interpreting it.
    let rest = std::io::copy(&mut input, &mut std::io::sink())?;
    let consumed_in_stop = match &stop {
        None => 0,
        Some(s) => match &s.reason {
            StopReason::Torn { available, .. } => *available,
            StopReason::BadMagic | StopReason::BadLength(_) => HEADER_LEN as u64,
            StopReason::Checksum { .. } | StopReason::Decode(_) => record_bytes.len() as u64,
        },
    };
    Ok(ScanReport {
        records,
        valid_bytes: offset,
        total_bytes: offset + consumed_in_stop + rest,
        stop,
    })
}

/// Scans a byte slice, returning the valid records and the report.
#[cfg(test)]
pub fn scan_bytes(bytes: &[u8]) -> (Vec<Record>, ScanReport) {
    let mut records = Vec::new();
    let report = scan(bytes, |r| records.push(r)).expect("reading a slice cannot fail");
    (records, report)
}
