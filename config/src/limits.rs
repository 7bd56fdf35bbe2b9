//! Every bound on what an input may claim, in one place (issue 13).
//!
//! Request bodies, plan files, array headers and run records are checked against these before
//! anything they describe is allocated, so no input can make the daemon or a command grow
//! without bound. The README's "Limits" table lists the same numbers; a test compares the two.

/// Largest HTTP request body the service reads, bytes (a bigger one gets 413).
pub const MAX_REQUEST_BODY_BYTES: usize = 1 << 20;

/// Most points one scan may visit (grid product or explicit list), before repeats.
pub const MAX_SCAN_POINTS: usize = 10_000;

/// Most points along one grid axis.
pub const MAX_SCAN_AXIS_POINTS: usize = 10_000;

/// Most acquisitions per scan point.
pub const MAX_SCAN_REPEATS: usize = 1_000;

/// Most acquisitions one scan may run in all (points x repeats).
pub const MAX_SCAN_ACQUISITIONS: usize = 100_000;

/// Longest acquisition (emission on), seconds: one day.
pub const MAX_ACQUISITION_S: f64 = 86_400.0;

/// Shortest camera frame period, microseconds (the simulated camera's fastest; the PF32's is 4).
pub const MIN_EXPOSURE_US: f64 = 1.0;

/// Longest camera frame period, microseconds (one second).
pub const MAX_EXPOSURE_US: f64 = 1e6;

/// Most elements an array file (`.npy`) or a run record may declare.
pub const MAX_ARRAY_ELEMENTS: usize = 1 << 26;

/// Most bytes of a run's manifest or a small JSON/TOML file read whole.
pub const MAX_SMALL_FILE_BYTES: u64 = 16 << 20;

/// Largest payload one run record may declare, bytes; a larger length field is corruption.
pub const MAX_RECORD_PAYLOAD_BYTES: u32 = 64 << 20;

/// Most bytes a damaged run log's resynchronisation may checksum while it looks for the next
/// valid record; past this the rest of the log is reported damaged without further search.
pub const MAX_RESYNC_CHECKED_BYTES: u64 = 1 << 32;

/// Longest run id (a run folder's name), characters.
pub const MAX_RUN_ID_CHARS: usize = 64;

/// Longest `.npy` header (the dictionary after the magic and length), bytes.
pub const MAX_NPY_HEADER_BYTES: usize = 1 << 16;

/// Most simultaneous HTTP connections; one more is closed at once. Abort and status keep
/// [`RESERVED_CONNECTIONS`] of these for themselves.
pub const MAX_CONNECTIONS: usize = 64;

/// Connections kept for `POST .../abort`, `POST /api/stop` and `GET /api/status` when the rest
/// are taken.
pub const RESERVED_CONNECTIONS: usize = 8;

/// Longest time a client may take to send a request's headers, seconds.
pub const HEADER_TIMEOUT_S: f64 = 10.0;

/// Longest time a client may take to send a request's body, seconds.
pub const BODY_TIMEOUT_S: f64 = 10.0;

/// Longest a kept-alive connection may stay idle between requests, seconds.
pub const IDLE_TIMEOUT_S: f64 = 30.0;

/// Shortest token accepted for a non-loopback listen address, characters.
pub const MIN_TOKEN_CHARS: usize = 16;

/// Least estimated entropy of a token for a non-loopback listen address, bits.
pub const MIN_TOKEN_BITS: f64 = 64.0;

/// Wrong-token attempts allowed per client address per minute before 429.
pub const MAX_BAD_TOKENS_PER_MINUTE: u32 = 10;
