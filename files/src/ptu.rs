//! PicoQuant PTU files (time-tagged TTTR records): the tagged header and the T2 / T3 records of
//! the PicoHarp 300, HydraHarp 400 (record formats 1 and 2), TimeHarp 260 N/P and MultiHarp,
//! read as a stream of [`Event`]s. `docs/ptu.md` describes the format and its sources.
//!
//! Nothing the header claims is allocated before it is checked: a tag's string, array or blob
//! length against the bytes left in the file and [`MAX_PTU_TAG_BYTES`], the number of tags
//! against [`MAX_PTU_TAGS`], and `TTResult_NumberOfRecords` against the bytes after
//! `Header_End`. Records are decoded one at a time from a buffered reader, so a file of any
//! length is read in constant memory. Every error names the file and the tag or byte offset.

use std::fs::File;
use std::io::{BufReader, ErrorKind, Read};
use std::path::{Path, PathBuf};

use allphotons_config::limits::{MAX_PTU_TAGS, MAX_PTU_TAG_BYTES};

use super::IoError;

/// The first 8 bytes of a PTU file.
pub const MAGIC: &[u8; 8] = b"PQTTTR\0\0";

/// Bytes of one header tag: identifier (32), index (4), type (4), value (8).
const TAG_BYTES: usize = 48;

/// Bytes of one TTTR record.
pub const RECORD_BYTES: u64 = 4;

/// Tag type codes (the `type` field of a tag).
mod tag_type {
    pub const EMPTY8: u32 = 0xFFFF_0008;
    pub const BOOL8: u32 = 0x0000_0008;
    pub const INT8: u32 = 0x1000_0008;
    pub const BITSET64: u32 = 0x1100_0008;
    pub const COLOR8: u32 = 0x1200_0008;
    pub const FLOAT8: u32 = 0x2000_0008;
    pub const TDATETIME: u32 = 0x2100_0008;
    pub const FLOAT8_ARRAY: u32 = 0x2001_FFFF;
    pub const ANSI_STRING: u32 = 0x4001_FFFF;
    pub const WIDE_STRING: u32 = 0x4002_FFFF;
    pub const BINARY_BLOB: u32 = 0xFFFF_FFFF;
}

/// The value of one header tag.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum TagValue {
    /// `tyEmpty8`: no value (e.g. `Header_End`).
    Empty,
    /// `tyBool8`: non-zero is true.
    Bool(bool),
    /// `tyInt8`: a signed 64-bit integer.
    Int(i64),
    /// `tyBitSet64`: 64 flag bits.
    BitSet(u64),
    /// `tyColor8`: a colour, 8 bytes.
    Color(u64),
    /// `tyFloat8`: an IEEE 754 double.
    Float(f64),
    /// `tyTDateTime`: days since 1899-12-30 (the Delphi / OLE date), as a double.
    DateTime(f64),
    /// `tyFloat8Array`: doubles following the tag.
    FloatArray(Vec<f64>),
    /// `tyAnsiString`: 8-bit text following the tag (read as Latin-1, cut at the first NUL).
    AnsiString(String),
    /// `tyWideString`: UTF-16LE text following the tag (cut at the first NUL).
    WideString(String),
    /// `tyBinaryBlob`: bytes following the tag.
    BinaryBlob(Vec<u8>),
}

/// One header tag.
#[derive(Debug, Clone, PartialEq)]
pub struct Tag {
    /// The identifier, e.g. `MeasDesc_Resolution`.
    pub name: String,
    /// The index for tags that repeat (one per channel, ...), -1 for a single tag.
    pub index: i32,
    /// The value.
    pub value: TagValue,
    /// Byte offset of the tag in the file.
    pub offset: u64,
}

/// How the 32 bits of a record are laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// PicoHarp 300 T3: nsync 16 bits, dtime 12, channel 4; channel 15 is special.
    PicoHarpT3,
    /// PicoHarp 300 T2: time 28 bits, channel 4; channel 15 is special.
    PicoHarpT2,
    /// HydraHarp / TimeHarp 260 / MultiHarp T3: nsync 10 bits, dtime 15, channel 6, special 1.
    /// `v1`: HydraHarp record format 1, where an overflow record is always one wrap.
    HydraT3 {
        /// Record format 1 (one wrap per overflow record).
        v1: bool,
    },
    /// HydraHarp / TimeHarp 260 / MultiHarp T2: time tag 25 bits, channel 6, special 1.
    /// `v1`: HydraHarp record format 1 (one wrap of 33 552 000 per overflow record).
    HydraT2 {
        /// Record format 1.
        v1: bool,
    },
}

/// The record types this reader decodes (`TTResultFormat_TTTRRecType`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum RecordType {
    /// PicoHarp 300, T3 mode (0x00010303).
    PicoHarpT3,
    /// PicoHarp 300, T2 mode (0x00010203).
    PicoHarpT2,
    /// HydraHarp 400 record format 1, T3 (0x00010304).
    HydraHarpV1T3,
    /// HydraHarp 400 record format 1, T2 (0x00010204).
    HydraHarpV1T2,
    /// HydraHarp 400 record format 2, T3 (0x01010304).
    HydraHarpV2T3,
    /// HydraHarp 400 record format 2, T2 (0x01010204).
    HydraHarpV2T2,
    /// TimeHarp 260 N, T3 (0x00010305).
    TimeHarp260NT3,
    /// TimeHarp 260 N, T2 (0x00010205).
    TimeHarp260NT2,
    /// TimeHarp 260 P, T3 (0x00010306).
    TimeHarp260PT3,
    /// TimeHarp 260 P, T2 (0x00010206).
    TimeHarp260PT2,
    /// MultiHarp (and the other "generic" T3 devices), T3 (0x00010307).
    MultiHarpT3,
    /// MultiHarp (and the other "generic" T2 devices), T2 (0x00010207).
    MultiHarpT2,
}

impl RecordType {
    /// Every record type, for messages and tests.
    pub const ALL: [RecordType; 12] = [
        RecordType::PicoHarpT3,
        RecordType::PicoHarpT2,
        RecordType::HydraHarpV1T3,
        RecordType::HydraHarpV1T2,
        RecordType::HydraHarpV2T3,
        RecordType::HydraHarpV2T2,
        RecordType::TimeHarp260NT3,
        RecordType::TimeHarp260NT2,
        RecordType::TimeHarp260PT3,
        RecordType::TimeHarp260PT2,
        RecordType::MultiHarpT3,
        RecordType::MultiHarpT2,
    ];

    /// The code stored in `TTResultFormat_TTTRRecType`.
    pub fn code(self) -> u32 {
        match self {
            RecordType::PicoHarpT3 => 0x0001_0303,
            RecordType::PicoHarpT2 => 0x0001_0203,
            RecordType::HydraHarpV1T3 => 0x0001_0304,
            RecordType::HydraHarpV1T2 => 0x0001_0204,
            RecordType::HydraHarpV2T3 => 0x0101_0304,
            RecordType::HydraHarpV2T2 => 0x0101_0204,
            RecordType::TimeHarp260NT3 => 0x0001_0305,
            RecordType::TimeHarp260NT2 => 0x0001_0205,
            RecordType::TimeHarp260PT3 => 0x0001_0306,
            RecordType::TimeHarp260PT2 => 0x0001_0206,
            RecordType::MultiHarpT3 => 0x0001_0307,
            RecordType::MultiHarpT2 => 0x0001_0207,
        }
    }

    /// The record type with this code, if it is one of [`RecordType::ALL`].
    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.code() == code)
    }

    /// A name for messages and summaries, e.g. `HydraHarp v2 T3`.
    pub fn name(self) -> &'static str {
        match self {
            RecordType::PicoHarpT3 => "PicoHarp T3",
            RecordType::PicoHarpT2 => "PicoHarp T2",
            RecordType::HydraHarpV1T3 => "HydraHarp v1 T3",
            RecordType::HydraHarpV1T2 => "HydraHarp v1 T2",
            RecordType::HydraHarpV2T3 => "HydraHarp v2 T3",
            RecordType::HydraHarpV2T2 => "HydraHarp v2 T2",
            RecordType::TimeHarp260NT3 => "TimeHarp 260 N T3",
            RecordType::TimeHarp260NT2 => "TimeHarp 260 N T2",
            RecordType::TimeHarp260PT3 => "TimeHarp 260 P T3",
            RecordType::TimeHarp260PT2 => "TimeHarp 260 P T2",
            RecordType::MultiHarpT3 => "MultiHarp T3",
            RecordType::MultiHarpT2 => "MultiHarp T2",
        }
    }

    /// The bit layout of its records.
    pub fn layout(self) -> Layout {
        match self {
            RecordType::PicoHarpT3 => Layout::PicoHarpT3,
            RecordType::PicoHarpT2 => Layout::PicoHarpT2,
            RecordType::HydraHarpV1T3 => Layout::HydraT3 { v1: true },
            RecordType::HydraHarpV1T2 => Layout::HydraT2 { v1: true },
            RecordType::HydraHarpV2T3
            | RecordType::TimeHarp260NT3
            | RecordType::TimeHarp260PT3
            | RecordType::MultiHarpT3 => Layout::HydraT3 { v1: false },
            RecordType::HydraHarpV2T2
            | RecordType::TimeHarp260NT2
            | RecordType::TimeHarp260PT2
            | RecordType::MultiHarpT2 => Layout::HydraT2 { v1: false },
        }
    }

    /// True for T3 (sync count + dtime) records, false for T2 (absolute time tags).
    pub fn is_t3(self) -> bool {
        matches!(self.layout(), Layout::PicoHarpT3 | Layout::HydraT3 { .. })
    }

    /// Highest dtime a T3 record can hold plus one (0 for T2 records).
    pub fn dtime_range(self) -> u32 {
        match self.layout() {
            Layout::PicoHarpT3 => 1 << 12,
            Layout::HydraT3 { .. } => 1 << 15,
            _ => 0,
        }
    }
}

/// A checked PTU header.
#[derive(Debug, Clone, PartialEq)]
pub struct PtuHeader {
    /// The format version string after the magic, e.g. `1.0.00`.
    pub version: String,
    /// Every tag up to and including `Header_End`, in file order.
    pub tags: Vec<Tag>,
    /// The record type.
    pub record_type: RecordType,
    /// `TTResult_NumberOfRecords`, checked against the bytes present.
    pub records: u64,
    /// `MeasDesc_GlobalResolution`, s: the sync period in T3 files, the time-tag unit in T2.
    pub global_resolution_s: f64,
    /// `MeasDesc_Resolution`, s: the dtime unit of T3 records (for T2 files, the tag if
    /// present, else the global resolution).
    pub resolution_s: f64,
    /// Byte offset of the first record (just after `Header_End`).
    pub data_offset: u64,
}

impl PtuHeader {
    /// The first tag of this name (any index).
    pub fn tag(&self, name: &str) -> Option<&Tag> {
        self.tags.iter().find(|t| t.name == name)
    }

    /// The sync (laser pulse) rate, Hz, where the file gives it: `TTResult_SyncRate` when it
    /// is a positive integer, else for T3 files one over the sync period
    /// (`MeasDesc_GlobalResolution`); T2 files without the tag: unknown.
    pub fn sync_rate_hz(&self) -> Option<f64> {
        match self.tag("TTResult_SyncRate").map(|t| &t.value) {
            Some(TagValue::Int(r)) if *r > 0 => Some(*r as f64),
            _ if self.record_type.is_t3() && self.global_resolution_s > 0.0 => {
                Some(1.0 / self.global_resolution_s)
            }
            _ => None,
        }
    }
}

/// One decoded record.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum Event {
    /// A detection on input `channel` (the record's channel field as stored).
    Photon {
        /// The channel field of the record.
        channel: u8,
        /// T3: the sync count since the start, overflows included; T2: the time tag since the
        /// start in units of the global resolution, overflows included.
        time: u64,
        /// T3: the start-stop time in units of the resolution; T2: 0.
        dtime: u32,
    },
    /// A marker (external TTL inputs) with its bit mask.
    Marker {
        /// Marker bits (1..=15).
        markers: u8,
        /// As for a photon: sync count (T3) or time tag (T2).
        time: u64,
    },
    /// A sync event of a HydraHarp-family T2 file (special record, channel 0).
    Sync {
        /// Time tag since the start in units of the global resolution.
        time: u64,
    },
    /// An overflow record: the time counter wrapped `wraps` times.
    Overflow {
        /// How many wraps this record stands for.
        wraps: u64,
    },
}

/// A streaming reader of a PTU file's records.
#[derive(Debug)]
pub struct PtuReader<R> {
    path: PathBuf,
    reader: R,
    header: PtuHeader,
    next_record: u64,
    overflow: u64,
    failed: bool,
}

impl PtuReader<BufReader<File>> {
    /// Opens a PTU file and reads its header.
    pub fn open(path: &Path) -> Result<Self, IoError> {
        let needed = "expected a PicoQuant .ptu file (TTTR records)";
        let file = File::open(path).map_err(|e| IoError::reading(path.to_owned(), e, needed))?;
        let len = file
            .metadata()
            .map_err(|e| IoError::reading(path.to_owned(), e, needed))?
            .len();
        Self::new(BufReader::new(file), len, path)
    }
}

impl<R: Read> PtuReader<R> {
    /// Reads the header from `reader`, which holds `file_len` bytes in all; `path` names the
    /// file in messages.
    pub fn new(mut reader: R, file_len: u64, path: &Path) -> Result<Self, IoError> {
        let header = read_header(&mut reader, file_len, path)?;
        Ok(PtuReader {
            path: path.to_owned(),
            reader,
            overflow: 0,
            next_record: 0,
            failed: false,
            header,
        })
    }

    /// The header.
    pub fn header(&self) -> &PtuHeader {
        &self.header
    }

    fn invalid(&self, message: String) -> IoError {
        IoError::Invalid {
            path: self.path.clone(),
            message,
        }
    }

    fn next_event(&mut self) -> Result<Event, IoError> {
        let n = self.next_record;
        let offset = self.header.data_offset + n * RECORD_BYTES;
        let mut bytes = [0u8; 4];
        if let Err(error) = self.reader.read_exact(&mut bytes) {
            return Err(if error.kind() == ErrorKind::UnexpectedEof {
                self.invalid(format!(
                    "truncated at byte offset {offset}: record {n} of {} is missing (the file \
                     shrank while it was read)",
                    self.header.records
                ))
            } else {
                IoError::Read {
                    path: self.path.clone(),
                    error,
                }
            });
        }
        self.next_record += 1;
        let record = u32::from_le_bytes(bytes);
        let decoded = decode(self.header.record_type.layout(), record, self.overflow);
        match decoded {
            Decoded::Event(Event::Overflow { wraps }, step) => {
                self.overflow = self.overflow.checked_add(step).ok_or_else(|| {
                    self.invalid(format!(
                        "record {n} at byte offset {offset}: the overflow count passes 2^64"
                    ))
                })?;
                Ok(Event::Overflow { wraps })
            }
            Decoded::Event(event, _) => Ok(event),
            Decoded::Undefined { channel } => Err(self.invalid(format!(
                "record {n} at byte offset {offset} (0x{record:08x}): a special record with \
                 channel {channel}, which {} records do not define; the file is corrupt or of \
                 a newer record format",
                self.header.record_type.name()
            ))),
        }
    }
}

impl<R: Read> Iterator for PtuReader<R> {
    type Item = Result<Event, IoError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed || self.next_record >= self.header.records {
            return None;
        }
        let event = self.next_event();
        self.failed = event.is_err();
        Some(event)
    }
}

/// What one record means, with the amount to add to the overflow counter.
enum Decoded {
    Event(Event, u64),
    Undefined { channel: u8 },
}

/// Decodes one record given the overflow counter so far (in sync counts or time-tag units).
fn decode(layout: Layout, record: u32, overflow: u64) -> Decoded {
    let photon = |channel: u32, time: u32, dtime: u32| {
        Decoded::Event(
            Event::Photon {
                channel: channel as u8,
                time: overflow + u64::from(time),
                dtime,
            },
            0,
        )
    };
    let marker = |markers: u32, time: u32| {
        Decoded::Event(
            Event::Marker {
                markers: markers as u8,
                time: overflow + u64::from(time),
            },
            0,
        )
    };
    let wrap = |wraps: u64, period: u64| Decoded::Event(Event::Overflow { wraps }, wraps * period);
    match layout {
        Layout::PicoHarpT3 => {
            let nsync = record & 0xFFFF;
            let dtime = (record >> 16) & 0xFFF;
            let channel = record >> 28;
            if channel != 15 {
                photon(channel, nsync, dtime)
            } else if dtime == 0 {
                wrap(1, 65_536)
            } else {
                marker(dtime & 0xF, nsync)
            }
        }
        Layout::PicoHarpT2 => {
            let time = record & 0x0FFF_FFFF;
            let channel = record >> 28;
            if channel != 15 {
                photon(channel, time, 0)
            } else if time & 0xF == 0 {
                wrap(1, 210_698_240)
            } else {
                // The low 4 bits are the marker bits, not time; the demo readers keep them in
                // the time (an error of at most 15 units), and so does this reader.
                marker(time & 0xF, time)
            }
        }
        Layout::HydraT3 { v1 } => {
            let nsync = record & 0x3FF;
            let dtime = (record >> 10) & 0x7FFF;
            let channel = (record >> 25) & 0x3F;
            if record >> 31 == 0 {
                photon(channel, nsync, dtime)
            } else if channel == 63 {
                let wraps = if v1 || nsync == 0 { 1 } else { nsync };
                wrap(u64::from(wraps), 1024)
            } else if (1..=15).contains(&channel) {
                marker(channel, nsync)
            } else {
                Decoded::Undefined {
                    channel: channel as u8,
                }
            }
        }
        Layout::HydraT2 { v1 } => {
            let time = record & 0x01FF_FFFF;
            let channel = (record >> 25) & 0x3F;
            if record >> 31 == 0 {
                photon(channel, time, 0)
            } else if channel == 63 {
                if v1 {
                    wrap(1, 33_552_000)
                } else {
                    wrap(u64::from(time.max(1)), 33_554_432)
                }
            } else if channel == 0 {
                Decoded::Event(
                    Event::Sync {
                        time: overflow + u64::from(time),
                    },
                    0,
                )
            } else if channel <= 15 {
                marker(channel, time)
            } else {
                Decoded::Undefined {
                    channel: channel as u8,
                }
            }
        }
    }
}

/// Reads exactly `buf.len()` bytes at `*offset`, or says what was cut off.
fn take<R: Read>(
    reader: &mut R,
    buf: &mut [u8],
    offset: &mut u64,
    path: &Path,
    what: &dyn Fn() -> String,
) -> Result<(), IoError> {
    match reader.read_exact(buf) {
        Ok(()) => {
            *offset += buf.len() as u64;
            Ok(())
        }
        Err(error) if error.kind() == ErrorKind::UnexpectedEof => Err(IoError::Invalid {
            path: path.to_owned(),
            message: format!(
                "truncated at byte offset {offset}: the file ends inside {} ({} bytes needed)",
                what(),
                buf.len()
            ),
        }),
        Err(error) => Err(IoError::Read {
            path: path.to_owned(),
            error,
        }),
    }
}

fn read_header<R: Read>(reader: &mut R, file_len: u64, path: &Path) -> Result<PtuHeader, IoError> {
    let invalid = |message: String| IoError::Invalid {
        path: path.to_owned(),
        message,
    };
    let mut offset = 0u64;
    let mut magic = [0u8; 8];
    take(reader, &mut magic, &mut offset, path, &|| {
        "the magic".to_owned()
    })?;
    if &magic != MAGIC {
        return Err(invalid(format!(
            "not a PicoQuant TTTR file: the first 8 bytes are {:?}, expected \"PQTTTR\" and two \
             NULs (a .ptu file; .phu histogram files are not read)",
            String::from_utf8_lossy(&magic)
        )));
    }
    let mut version = [0u8; 8];
    take(reader, &mut version, &mut offset, path, &|| {
        "the version".to_owned()
    })?;
    let version = c_string(&version);

    let mut tags: Vec<Tag> = Vec::new();
    loop {
        if offset >= file_len {
            return Err(invalid(format!(
                "no Header_End tag: the file ends at byte offset {offset} after {} tags{}; \
                 it is truncated or not a complete PTU file",
                tags.len(),
                tags.last()
                    .map(|t| format!(" (the last is {})", t.name))
                    .unwrap_or_default()
            )));
        }
        if tags.len() >= MAX_PTU_TAGS {
            return Err(invalid(format!(
                "more than {MAX_PTU_TAGS} header tags before Header_End (at byte offset \
                 {offset}); the header is corrupt"
            )));
        }
        let tag_offset = offset;
        let mut raw = [0u8; TAG_BYTES];
        let count = tags.len();
        take(reader, &mut raw, &mut offset, path, &|| {
            format!("header tag {count}")
        })?;
        let name = c_string(&raw[..32]);
        let index = i32::from_le_bytes(raw[32..36].try_into().expect("4 bytes"));
        let kind = u32::from_le_bytes(raw[36..40].try_into().expect("4 bytes"));
        let value: [u8; 8] = raw[40..48].try_into().expect("8 bytes");
        let int = u64::from_le_bytes(value);
        let value = match kind {
            tag_type::EMPTY8 => TagValue::Empty,
            tag_type::BOOL8 => TagValue::Bool(int != 0),
            tag_type::INT8 => TagValue::Int(int as i64),
            tag_type::BITSET64 => TagValue::BitSet(int),
            tag_type::COLOR8 => TagValue::Color(int),
            tag_type::FLOAT8 => TagValue::Float(f64::from_bits(int)),
            tag_type::TDATETIME => TagValue::DateTime(f64::from_bits(int)),
            tag_type::FLOAT8_ARRAY
            | tag_type::ANSI_STRING
            | tag_type::WIDE_STRING
            | tag_type::BINARY_BLOB => {
                let left = file_len.saturating_sub(offset);
                if int > left {
                    return Err(invalid(format!(
                        "tag {name} at byte offset {tag_offset} claims {int} bytes of data but \
                         only {left} bytes follow it; the file is truncated or corrupt"
                    )));
                }
                if int > MAX_PTU_TAG_BYTES {
                    return Err(invalid(format!(
                        "tag {name} at byte offset {tag_offset} claims {int} bytes of data, \
                         above the {MAX_PTU_TAG_BYTES}-byte limit for one tag"
                    )));
                }
                if kind == tag_type::FLOAT8_ARRAY && !int.is_multiple_of(8) {
                    return Err(invalid(format!(
                        "tag {name} at byte offset {tag_offset}: a float array of {int} bytes, \
                         not a whole number of 8-byte doubles"
                    )));
                }
                // Checked above: at most MAX_PTU_TAG_BYTES and present in the file.
                let mut data = vec![0u8; int as usize];
                take(reader, &mut data, &mut offset, path, &|| {
                    format!("the data of tag {name}")
                })?;
                match kind {
                    tag_type::FLOAT8_ARRAY => TagValue::FloatArray(
                        data.chunks_exact(8)
                            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
                            .collect(),
                    ),
                    tag_type::ANSI_STRING => TagValue::AnsiString(
                        data.iter()
                            .take_while(|&&b| b != 0)
                            .map(|&b| char::from(b))
                            .collect(),
                    ),
                    tag_type::WIDE_STRING => {
                        let units: Vec<u16> = data
                            .chunks_exact(2)
                            .map(|c| u16::from_le_bytes([c[0], c[1]]))
                            .take_while(|&u| u != 0)
                            .collect();
                        TagValue::WideString(String::from_utf16_lossy(&units))
                    }
                    _ => TagValue::BinaryBlob(data),
                }
            }
            other => {
                return Err(invalid(format!(
                    "tag {name} at byte offset {tag_offset} has the unknown tag type \
                     0x{other:08x}; the header is corrupt or of a newer format"
                )))
            }
        };
        let end = name == "Header_End";
        tags.push(Tag {
            name,
            index,
            value,
            offset: tag_offset,
        });
        if end {
            break;
        }
    }
    let data_offset = offset;

    let find = |name: &str| tags.iter().find(|t| t.name == name);
    let need_int = |name: &str| -> Result<i64, IoError> {
        match find(name) {
            Some(Tag {
                value: TagValue::Int(v),
                ..
            }) => Ok(*v),
            Some(t) => Err(invalid(format!(
                "tag {name} at byte offset {} is {:?}, expected an integer",
                t.offset, t.value
            ))),
            None => Err(invalid(format!(
                "the header has no {name} tag; it is needed to read the records"
            ))),
        }
    };
    let float = |name: &str| -> Result<Option<f64>, IoError> {
        match find(name) {
            Some(Tag {
                value: TagValue::Float(v),
                ..
            }) if v.is_finite() && *v > 0.0 => Ok(Some(*v)),
            Some(t) => Err(invalid(format!(
                "tag {name} at byte offset {} is {:?}, expected a positive time in seconds",
                t.offset, t.value
            ))),
            None => Ok(None),
        }
    };
    let code = need_int("TTResultFormat_TTTRRecType")?;
    let record_type = u32::try_from(code)
        .ok()
        .and_then(RecordType::from_code)
        .ok_or_else(|| {
            let tag = find("TTResultFormat_TTTRRecType").expect("found above");
            invalid(format!(
                "tag TTResultFormat_TTTRRecType at byte offset {} holds the unknown record type \
                 0x{code:08x}; this reader knows {}",
                tag.offset,
                RecordType::ALL
                    .iter()
                    .map(|t| format!("{} (0x{:08x})", t.name(), t.code()))
                    .collect::<Vec<_>>()
                    .join(", ")
            ))
        })?;
    let records = need_int("TTResult_NumberOfRecords")?;
    let records = u64::try_from(records).map_err(|_| {
        invalid(format!(
            "TTResult_NumberOfRecords is {records}, a negative record count"
        ))
    })?;
    let left = file_len.saturating_sub(data_offset);
    if records.checked_mul(RECORD_BYTES).is_none_or(|b| b > left) {
        return Err(invalid(format!(
            "truncated: TTResult_NumberOfRecords claims {records} records ({} bytes) but only \
             {left} bytes follow Header_End at byte offset {data_offset}",
            records.saturating_mul(RECORD_BYTES)
        )));
    }
    let global_resolution_s = float("MeasDesc_GlobalResolution")?.ok_or_else(|| {
        invalid(
            "the header has no MeasDesc_GlobalResolution tag (the sync period or time-tag \
             unit, s); it is needed to time the records"
                .to_owned(),
        )
    })?;
    let resolution_s = match float("MeasDesc_Resolution")? {
        Some(r) => r,
        None if !record_type.is_t3() => global_resolution_s,
        None => {
            return Err(invalid(
                "the header has no MeasDesc_Resolution tag (the dtime unit of T3 records, s)"
                    .to_owned(),
            ))
        }
    };
    Ok(PtuHeader {
        version,
        tags,
        record_type,
        records,
        global_resolution_s,
        resolution_s,
        data_offset,
    })
}

/// Text up to the first NUL, non-ASCII bytes replaced.
fn c_string(bytes: &[u8]) -> String {
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..end]).into_owned()
}

#[cfg(test)]
mod tests {
    //! The files here are written byte by byte from the published layout (tag = 32-byte name,
    //! i32 index, u32 type, 8-byte value; records as little-endian u32), not by any code of
    //! the reader.
    use super::*;

    const PATH: &str = "test.ptu";

    /// A hand-built header: each tag as (name, type code, 8-byte value, trailing data).
    struct Header(Vec<u8>);

    impl Header {
        fn new() -> Self {
            let mut b = b"PQTTTR\0\0".to_vec();
            b.extend_from_slice(b"1.0.00\0\0");
            Header(b)
        }
        fn raw(mut self, name: &str, kind: u32, value: u64, data: &[u8]) -> Self {
            let mut id = [0u8; 32];
            id[..name.len()].copy_from_slice(name.as_bytes());
            self.0.extend_from_slice(&id);
            self.0.extend_from_slice(&(-1i32).to_le_bytes());
            self.0.extend_from_slice(&kind.to_le_bytes());
            self.0.extend_from_slice(&value.to_le_bytes());
            self.0.extend_from_slice(data);
            self
        }
        fn int(self, name: &str, v: i64) -> Self {
            self.raw(name, 0x1000_0008, v as u64, &[])
        }
        fn float(self, name: &str, v: f64) -> Self {
            self.raw(name, 0x2000_0008, v.to_bits(), &[])
        }
        fn standard(self, code: u32, records: i64) -> Self {
            self.int("TTResultFormat_TTTRRecType", i64::from(code))
                .int("TTResult_NumberOfRecords", records)
                .float("MeasDesc_GlobalResolution", 50e-9)
                .float("MeasDesc_Resolution", 4e-12)
        }
        fn end(self) -> Self {
            self.raw("Header_End", 0xFFFF_0008, 0, &[])
        }
        fn records(mut self, records: &[u32]) -> Vec<u8> {
            for r in records {
                self.0.extend_from_slice(&r.to_le_bytes());
            }
            self.0
        }
    }

    fn open(bytes: &[u8]) -> Result<PtuReader<&[u8]>, IoError> {
        PtuReader::new(bytes, bytes.len() as u64, Path::new(PATH))
    }

    fn events(bytes: &[u8]) -> Vec<Event> {
        open(bytes).unwrap().collect::<Result<Vec<_>, _>>().unwrap()
    }

    fn error(bytes: &[u8]) -> String {
        match open(bytes) {
            Ok(reader) => match reader.collect::<Result<Vec<_>, _>>() {
                Ok(events) => panic!("read {} events", events.len()),
                Err(e) => e.to_string(),
            },
            Err(e) => e.to_string(),
        }
    }

    fn photon(channel: u8, time: u64, dtime: u32) -> Event {
        Event::Photon {
            channel,
            time,
            dtime,
        }
    }

    #[test]
    fn every_tag_type_is_read() {
        let wide: Vec<u8> = "Zeit µs\0"
            .encode_utf16()
            .flat_map(|u| u.to_le_bytes())
            .collect();
        let floats: Vec<u8> = [1.5f64, -2.0]
            .iter()
            .flat_map(|f| f.to_le_bytes())
            .collect();
        let bytes = Header::new()
            .raw("E", 0xFFFF_0008, 0, &[])
            .raw("B", 0x0000_0008, 1, &[])
            .raw("I", 0x1000_0008, (-7i64) as u64, &[])
            .raw("S", 0x1100_0008, 0xF0, &[])
            .raw("C", 0x1200_0008, 0x00FF_00FF, &[])
            .raw("F", 0x2000_0008, 0.25f64.to_bits(), &[])
            .raw("D", 0x2100_0008, 45000.5f64.to_bits(), &[])
            .raw("A", 0x2001_FFFF, 16, &floats)
            .raw("T", 0x4001_FFFF, 8, b"caf\xe9\0\0\0\0")
            .raw("W", 0x4002_FFFF, wide.len() as u64, &wide)
            .raw("X", 0xFFFF_FFFF, 3, &[1, 2, 3])
            .standard(0x0001_0303, 0)
            .end()
            .records(&[]);
        let reader = open(&bytes).unwrap();
        let h = reader.header();
        let value = |n: &str| h.tag(n).unwrap().value.clone();
        assert_eq!(h.version, "1.0.00");
        assert_eq!(value("E"), TagValue::Empty);
        assert_eq!(value("B"), TagValue::Bool(true));
        assert_eq!(value("I"), TagValue::Int(-7));
        assert_eq!(value("S"), TagValue::BitSet(0xF0));
        assert_eq!(value("C"), TagValue::Color(0x00FF_00FF));
        assert_eq!(value("F"), TagValue::Float(0.25));
        assert_eq!(value("D"), TagValue::DateTime(45000.5));
        assert_eq!(value("A"), TagValue::FloatArray(vec![1.5, -2.0]));
        assert_eq!(value("T"), TagValue::AnsiString("café".to_owned()));
        assert_eq!(value("W"), TagValue::WideString("Zeit µs".to_owned()));
        assert_eq!(value("X"), TagValue::BinaryBlob(vec![1, 2, 3]));
        assert_eq!(h.record_type, RecordType::PicoHarpT3);
        assert_eq!(h.data_offset, bytes.len() as u64);
        assert_eq!(h.tag("T").unwrap().offset, 16 + 8 * 48 + 16);
        assert_eq!(reader.count(), 0);
    }

    #[test]
    fn picoharp_t3_photons_overflows_and_markers() {
        let rec = |ch: u32, dtime: u32, nsync: u32| (ch << 28) | (dtime << 16) | nsync;
        let bytes = Header::new().standard(0x0001_0303, 5).end().records(&[
            rec(1, 100, 7),
            rec(15, 0, 0), // overflow: +65536
            rec(2, 4095, 65535),
            rec(15, 0b0100, 9), // marker 4
            rec(15, 0, 123),    // overflow again (nsync ignored)
        ]);
        assert_eq!(
            events(&bytes),
            vec![
                photon(1, 7, 100),
                Event::Overflow { wraps: 1 },
                photon(2, 65_536 + 65_535, 4095),
                Event::Marker {
                    markers: 4,
                    time: 65_536 + 9
                },
                Event::Overflow { wraps: 1 },
            ]
        );
    }

    #[test]
    fn hydraharp_t3_overflow_counts_by_version() {
        let rec = |sp: u32, ch: u32, dtime: u32, nsync: u32| {
            (sp << 31) | (ch << 25) | (dtime << 10) | nsync
        };
        let records = [
            rec(0, 0, 32767, 1023),
            rec(1, 63, 0, 3), // v2: 3 wraps; v1: 1 wrap
            rec(0, 5, 12, 2),
            rec(1, 63, 0, 0), // one wrap in both
            rec(1, 2, 0, 10), // marker 2
        ];
        for (code, wraps) in [(0x0101_0304u32, 3u64), (0x0001_0304, 1)] {
            let bytes = Header::new().standard(code, 5).end().records(&records);
            let o = wraps * 1024;
            assert_eq!(
                events(&bytes),
                vec![
                    photon(0, 1023, 32767),
                    Event::Overflow { wraps },
                    photon(5, o + 2, 12),
                    Event::Overflow { wraps: 1 },
                    Event::Marker {
                        markers: 2,
                        time: o + 1024 + 10
                    },
                ],
                "0x{code:08x}"
            );
        }
        // TimeHarp 260 and MultiHarp T3 read as HydraHarp v2.
        for t in [
            RecordType::TimeHarp260NT3,
            RecordType::TimeHarp260PT3,
            RecordType::MultiHarpT3,
        ] {
            assert_eq!(t.layout(), Layout::HydraT3 { v1: false });
        }
        let bytes = Header::new()
            .standard(0x0101_0304, 1)
            .end()
            .records(&[rec(1, 20, 0, 0)]);
        let e = error(&bytes);
        assert!(
            e.contains("record 0 at byte offset") && e.contains("special record with channel 20"),
            "{e}"
        );
    }

    #[test]
    fn t2_records_of_both_families() {
        let hh = |sp: u32, ch: u32, t: u32| (sp << 31) | (ch << 25) | t;
        let bytes = Header::new().standard(0x0101_0204, 5).end().records(&[
            hh(1, 0, 1000), // sync
            hh(0, 1, 1500), // photon on channel field 1
            hh(1, 63, 2),   // two wraps of 2^25
            hh(1, 3, 5),    // marker 3
            hh(0, 0, 0x1FF_FFFF),
        ]);
        let w = 2 * 33_554_432;
        assert_eq!(
            events(&bytes),
            vec![
                Event::Sync { time: 1000 },
                photon(1, 1500, 0),
                Event::Overflow { wraps: 2 },
                Event::Marker {
                    markers: 3,
                    time: w + 5
                },
                photon(0, w + 0x1FF_FFFF, 0),
            ]
        );
        let ph = |ch: u32, t: u32| (ch << 28) | t;
        let bytes = Header::new().standard(0x0001_0203, 4).end().records(&[
            ph(0, 77),
            ph(15, 0x100),
            ph(1, 5),
            ph(15, 0x32),
        ]);
        assert_eq!(
            events(&bytes),
            vec![
                photon(0, 77, 0),
                Event::Overflow { wraps: 1 },
                photon(1, 210_698_240 + 5, 0),
                Event::Marker {
                    markers: 2,
                    time: 210_698_240 + 0x32
                },
            ]
        );
        // T2 files may leave out MeasDesc_Resolution: the global resolution is the unit.
        let bytes = Header::new()
            .int("TTResultFormat_TTTRRecType", 0x0001_0207)
            .int("TTResult_NumberOfRecords", 0)
            .float("MeasDesc_GlobalResolution", 5e-12)
            .end()
            .records(&[]);
        assert_eq!(open(&bytes).unwrap().header().resolution_s, 5e-12);
    }

    #[test]
    fn truncated_files_say_where() {
        let full = Header::new()
            .raw("Note", 0x4001_FFFF, 8, b"abcdefgh")
            .standard(0x0001_0303, 2)
            .end()
            .records(&[1, 2]);
        let header_end = full.len() - 8;
        for (cut, wanted) in [
            (
                3,
                "truncated at byte offset 0: the file ends inside the magic",
            ),
            (
                12,
                "truncated at byte offset 8: the file ends inside the version",
            ),
            (
                40,
                "truncated at byte offset 16: the file ends inside header tag 0",
            ),
            (
                16 + 48 + 3,
                "tag Note at byte offset 16 claims 8 bytes of data but only 3",
            ),
            (
                16 + 48 + 8,
                "no Header_End tag: the file ends at byte offset 72 after 1 tags",
            ),
            (16 + 48 + 8 + 48 * 2 + 5, "inside header tag 3"),
            (
                header_end,
                "claims 2 records (8 bytes) but only 0 bytes follow Header_End",
            ),
            (
                full.len() - 1,
                "claims 2 records (8 bytes) but only 7 bytes follow Header_End",
            ),
        ] {
            let e = error(&full[..cut]);
            assert!(e.starts_with("test.ptu: "), "{cut}: {e}");
            assert!(e.contains(wanted), "cut at {cut}: {e}");
        }
        assert_eq!(events(&full).len(), 2);
    }

    #[test]
    fn a_reader_that_ends_early_gives_the_record_offset() {
        let full = Header::new()
            .standard(0x0001_0303, 3)
            .end()
            .records(&[1, 2, 3]);
        let short = &full[..full.len() - 4];
        // The length claims the whole file, the bytes stop a record early.
        let reader = PtuReader::new(short, full.len() as u64, Path::new(PATH)).unwrap();
        let offset = full.len() - 4;
        let e = reader
            .collect::<Result<Vec<_>, _>>()
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(&format!("truncated at byte offset {offset}: record 2 of 3")),
            "{e}"
        );
    }

    #[test]
    fn unknown_codes_and_missing_tags_are_named() {
        let e = error(&Header::new().standard(0x0001_0309, 0).end().records(&[]));
        assert!(
            e.contains("TTResultFormat_TTTRRecType at byte offset 16 holds the unknown record type 0x00010309")
                && e.contains("MultiHarp T2 (0x00010207)"),
            "{e}"
        );
        let e = error(
            &Header::new()
                .standard(0x0001_0303, 0)
                .raw("Odd", 0x3000_0008, 0, &[])
                .end()
                .records(&[]),
        );
        assert!(
            e.contains("tag Odd at byte offset 208 has the unknown tag type 0x30000008"),
            "{e}"
        );
        let e = error(
            &Header::new()
                .int("TTResultFormat_TTTRRecType", 0x0001_0303)
                .float("MeasDesc_GlobalResolution", 1e-8)
                .end()
                .records(&[]),
        );
        assert!(e.contains("no TTResult_NumberOfRecords tag"), "{e}");
        let e = error(b"PQHISTO\0........");
        assert!(e.contains("not a PicoQuant TTTR file"), "{e}");
    }

    #[test]
    fn a_missing_header_end_is_named() {
        let e = error(&Header::new().standard(0x0001_0303, 0).records(&[]));
        assert!(
            e.contains(
                "no Header_End tag: the file ends at byte offset 208 after 4 tags (the last is \
                 MeasDesc_Resolution)"
            ),
            "{e}"
        );
    }

    #[test]
    fn huge_claims_are_refused_before_allocating() {
        // 2^40 bytes of string: the check runs before any buffer exists (allocating it would
        // abort the test process).
        let bytes = Header::new()
            .raw("Big", 0x4001_FFFF, 1 << 40, b"short")
            .end()
            .records(&[]);
        let e = error(&bytes);
        assert!(
            e.contains("tag Big at byte offset 16 claims 1099511627776 bytes of data but only 53 bytes follow it"),
            "{e}"
        );
        // Present but above the per-tag limit.
        let n = MAX_PTU_TAG_BYTES + 8;
        let bytes = Header::new().raw("Blob", 0xFFFF_FFFF, n, &[]).0;
        let mut reader = bytes.as_slice().chain(std::io::repeat(0).take(n));
        let e = read_header(&mut reader, bytes.len() as u64 + n, Path::new(PATH))
            .unwrap_err()
            .to_string();
        assert!(e.contains("above the 16777216-byte limit"), "{e}");
        // A record count that does not fit the file, even times 4.
        let e = error(
            &Header::new()
                .standard(0x0001_0303, i64::MAX)
                .end()
                .records(&[0]),
        );
        assert!(
            e.contains(&format!("claims {} records", i64::MAX)) && e.contains("only 4 bytes"),
            "{e}"
        );
    }

    #[test]
    fn record_type_codes_round_trip() {
        for t in RecordType::ALL {
            assert_eq!(RecordType::from_code(t.code()), Some(t));
            assert_eq!(t.is_t3(), t.name().ends_with("T3"), "{}", t.name());
        }
        assert_eq!(RecordType::from_code(0x0001_0308), None);
    }
}
