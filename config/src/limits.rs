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

/// Most tags one scan localization may report.
pub const MAX_SCAN_TAGS: usize = 10;

/// Shortest counting time per scan point and repeat, seconds.
pub const MIN_SCAN_DWELL_S: f64 = 1e-3;

/// Longest counting time per scan point and repeat, seconds: one hour.
pub const MAX_SCAN_DWELL_S: f64 = 3_600.0;

/// Longest settling time after a scan move, seconds.
pub const MAX_SCAN_SETTLE_S: f64 = 60.0;

/// Longest planned scan, points x repeats x (dwell + settle), seconds: seven days.
pub const MAX_SCAN_S: f64 = 7.0 * 86_400.0;

/// Shortest laser wavelength any plan or rig may ask for, nm (a supercontinuum's blue end).
pub const MIN_WAVELENGTH_NM: f64 = 200.0;

/// Longest laser wavelength any plan or rig may ask for, nm (a supercontinuum's red end).
pub const MAX_WAVELENGTH_NM: f64 = 2_500.0;

/// Longest acquisition (emission on), seconds: one day.
pub const MAX_ACQUISITION_S: f64 = 86_400.0;

/// Shortest camera frame period, microseconds (the simulated camera's fastest; the PF32's is 4).
pub const MIN_EXPOSURE_US: f64 = 1.0;

/// Longest camera frame period, microseconds (one second).
pub const MAX_EXPOSURE_US: f64 = 1e6;

/// Longest length a `scene.toml` may state (slab depths, pixel pitch, spot size and centre), mm.
pub const MAX_SCENE_LENGTH_MM: f64 = 1_000.0;

/// Longest time a `scene.toml` may state (bin width, |t0|, IRF width), ps: one microsecond.
pub const MAX_SCENE_TIME_PS: f64 = 1e6;

/// Highest refractive index a `scene.toml` may state (inside or outside the slab).
pub const MAX_REFRACTIVE_INDEX: f64 = 3.0;

/// Highest reduced scattering coefficient mu_s' a scene may state, 1/mm.
pub const MAX_MU_S_PRIME_PER_MM: f64 = 100.0;

/// Highest absorption coefficient mu_a a scene may state, 1/mm.
pub const MAX_MU_A_PER_MM: f64 = 10.0;

/// Most effective replay photons a scene may state (`sensor.replay_effective_photons`).
pub const MAX_REPLAY_EFFECTIVE_PHOTONS: f64 = 1e15;

/// Largest replay variance coefficient a scene may state (`sensor.replay_variance_coefficients`).
pub const MAX_REPLAY_VARIANCE_COEFFICIENT: f64 = 1e3;

/// Most elements an array file (`.npy`) or a run record may declare.
pub const MAX_ARRAY_ELEMENTS: usize = 1 << 26;

/// Most bytes of a run's manifest or a small JSON/TOML file read whole.
pub const MAX_SMALL_FILE_BYTES: u64 = 16 << 20;

/// Largest payload one run record may declare, bytes; a larger length field is corruption.
pub const MAX_RECORD_PAYLOAD_BYTES: u32 = 64 << 20;

/// Most detections a photon-mode run keeps (about 9 bytes each in its log, so at most about
/// 0.9 GB); the acquisition ends (`stopped_by` `detection_cap`) once it has them, and an
/// export reads no more.
pub const MAX_RUN_DETECTIONS: u64 = 100_000_000;

/// Most detections in one photon record: an increment is taken early when its photons reach
/// it, so a record stays far below [`MAX_RECORD_PAYLOAD_BYTES`] (at most 9 bytes a photon).
pub const MAX_BATCH_DETECTIONS: usize = 1 << 22;

/// Most bytes a damaged run log's resynchronisation may checksum while it looks for the next
/// valid record; past this the rest of the log is reported damaged without further search.
pub const MAX_RESYNC_CHECKED_BYTES: u64 = 1 << 32;

/// Longest run id (a run folder's name), characters.
pub const MAX_RUN_ID_CHARS: usize = 64;

/// Longest `.npy` header (the dictionary after the magic and length), bytes.
pub const MAX_NPY_HEADER_BYTES: usize = 1 << 16;

/// Most tags a PicoQuant PTU header may hold before `Header_End`.
pub const MAX_PTU_TAGS: usize = 1 << 16;

/// Largest value one PTU header tag may carry (a string, float array or binary blob), bytes.
pub const MAX_PTU_TAG_BYTES: u64 = 16 << 20;

/// Most simultaneous HTTP connections for any request; past it the oldest idle one is
/// closed, or, with none idle, the newcomer may only stop, abort or read the status (on one of
/// [`RESERVED_CONNECTIONS`] more).
pub const MAX_CONNECTIONS: usize = 64;

/// Connections kept, beyond [`MAX_CONNECTIONS`], for `POST .../abort`, `POST /api/stop` and
/// `GET /api/status` when the rest are taken.
pub const RESERVED_CONNECTIONS: usize = 8;

/// Longest time a connection may wait for a complete request head, seconds, counted from when
/// it opened or its previous response ended: it bounds slow senders and idle kept-alive
/// connections alike (a browser simply reconnects).
pub const HEADER_TIMEOUT_S: f64 = 10.0;

/// Longest time a client may take to send a request's body, seconds.
pub const BODY_TIMEOUT_S: f64 = 10.0;

/// Shortest token accepted for a non-loopback listen address, characters.
pub const MIN_TOKEN_CHARS: usize = 16;

/// Least estimated entropy of a token for a non-loopback listen address, bits.
pub const MIN_TOKEN_BITS: f64 = 64.0;

/// Wrong-token attempts allowed per client address per minute before 429.
pub const MAX_BAD_TOKENS_PER_MINUTE: u32 = 10;

/// Why `token` is too weak to guard a non-loopback address, or `None` when it is strong enough.
///
/// The estimate is deliberately pessimistic: the token's length times the smaller of the bits
/// per character its character classes allow (lower, upper, digits, others: log2 of their
/// sizes summed) and the empirical Shannon entropy of its characters. A random hex string of 32
/// characters scores about 120 bits; `aaaaaaaaaaaaaaaa` scores 0; 16 random letters and digits
/// about 60, which is refused.
pub fn token_weakness(token: &str) -> Option<String> {
    let chars: Vec<char> = token.chars().collect();
    if chars.len() < MIN_TOKEN_CHARS {
        return Some(format!(
            "the token has {} characters; a token for a non-loopback address needs at least \
             {MIN_TOKEN_CHARS} random characters (e.g. `openssl rand -hex 32`)",
            chars.len()
        ));
    }
    let bits = token_bits(token);
    if bits < MIN_TOKEN_BITS {
        return Some(format!(
            "the token carries about {bits:.0} bits of entropy; a token for a non-loopback \
             address needs at least {MIN_TOKEN_BITS:.0} (use more random characters, e.g. \
             `openssl rand -hex 32`)"
        ));
    }
    None
}

/// The pessimistic entropy estimate of [`token_weakness`], bits.
pub fn token_bits(token: &str) -> f64 {
    let chars: Vec<char> = token.chars().collect();
    if chars.is_empty() {
        return 0.0;
    }
    let classes = [
        (chars.iter().any(char::is_ascii_lowercase), 26.0),
        (chars.iter().any(char::is_ascii_uppercase), 26.0),
        (chars.iter().any(char::is_ascii_digit), 10.0),
        (chars.iter().any(|c| !c.is_ascii_alphanumeric()), 32.0),
    ];
    let alphabet: f64 = classes.iter().filter(|(any, _)| *any).map(|(_, n)| n).sum();
    let mut counts = std::collections::BTreeMap::new();
    for c in &chars {
        *counts.entry(*c).or_insert(0usize) += 1;
    }
    let n = chars.len() as f64;
    let shannon: f64 = counts
        .values()
        .map(|&k| {
            let p = k as f64 / n;
            -p * p.log2()
        })
        .sum();
    n * alphabet.log2().min(shannon)
}

/// Every limit above by name with its value as the README prints it (plain digits with
/// thousands separators; powers of two of a KiB or more as `N KiB/MiB/GiB`; large or small
/// reals in exponent form).
pub fn all() -> Vec<(&'static str, String)> {
    macro_rules! rows {
        ($($name:ident),* $(,)?) => {
            vec![$((stringify!($name), Shown::shown(&$name, stringify!($name).ends_with("_BYTES")))),*]
        };
    }
    rows![
        MAX_REQUEST_BODY_BYTES,
        MAX_SCAN_POINTS,
        MAX_SCAN_AXIS_POINTS,
        MAX_SCAN_REPEATS,
        MAX_SCAN_ACQUISITIONS,
        MAX_SCAN_TAGS,
        MIN_SCAN_DWELL_S,
        MAX_SCAN_DWELL_S,
        MAX_SCAN_SETTLE_S,
        MAX_SCAN_S,
        MIN_WAVELENGTH_NM,
        MAX_WAVELENGTH_NM,
        MAX_ACQUISITION_S,
        MIN_EXPOSURE_US,
        MAX_EXPOSURE_US,
        MAX_SCENE_LENGTH_MM,
        MAX_SCENE_TIME_PS,
        MAX_REFRACTIVE_INDEX,
        MAX_MU_S_PRIME_PER_MM,
        MAX_MU_A_PER_MM,
        MAX_REPLAY_EFFECTIVE_PHOTONS,
        MAX_REPLAY_VARIANCE_COEFFICIENT,
        MAX_ARRAY_ELEMENTS,
        MAX_SMALL_FILE_BYTES,
        MAX_RECORD_PAYLOAD_BYTES,
        MAX_RUN_DETECTIONS,
        MAX_BATCH_DETECTIONS,
        MAX_RESYNC_CHECKED_BYTES,
        MAX_RUN_ID_CHARS,
        MAX_NPY_HEADER_BYTES,
        MAX_PTU_TAGS,
        MAX_PTU_TAG_BYTES,
        MAX_CONNECTIONS,
        RESERVED_CONNECTIONS,
        HEADER_TIMEOUT_S,
        BODY_TIMEOUT_S,
        MIN_TOKEN_CHARS,
        MIN_TOKEN_BITS,
        MAX_BAD_TOKENS_PER_MINUTE,
    ]
}

/// How a limit's value reads in the README.
trait Shown {
    /// `bytes`: the limit is a size, so powers of two read as KiB, MiB, GiB.
    fn shown(&self, bytes: bool) -> String;
}

impl Shown for usize {
    fn shown(&self, bytes: bool) -> String {
        (*self as u64).shown(bytes)
    }
}

impl Shown for u32 {
    fn shown(&self, bytes: bool) -> String {
        u64::from(*self).shown(bytes)
    }
}

impl Shown for u64 {
    fn shown(&self, bytes: bool) -> String {
        let v = *self;
        if v >= 1 << 10 && v.is_power_of_two() {
            if !bytes {
                return format!("{} (2^{})", grouped(v), v.trailing_zeros());
            }
            for (unit, shift) in [("GiB", 30), ("MiB", 20), ("KiB", 10)] {
                if v >= 1 << shift {
                    return format!("{} {unit} ({})", v >> shift, grouped(v));
                }
            }
        }
        grouped(v)
    }
}

impl Shown for f64 {
    fn shown(&self, _bytes: bool) -> String {
        let v = *self;
        if v != 0.0 && !(1e-2..1e6).contains(&v.abs()) {
            format!("{v:e}")
        } else if v.fract() == 0.0 {
            grouped(v as u64)
        } else {
            format!("{v}")
        }
    }
}

fn grouped(v: u64) -> String {
    let digits = v.to_string();
    let mut out = String::new();
    for (i, c) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}

/// The README's "Limits" table: every limit, its value and the first sentence of its doc.
pub fn markdown_table() -> String {
    let source = include_str!("limits.rs");
    let mut out = String::from("| limit | value | what it bounds |\n|---|---|---|\n");
    for (name, value) in all() {
        let what = doc_of(source, name);
        out.push_str(&format!("| `{name}` | {value} | {what} |\n"));
    }
    out
}

/// The first sentence of the `///` lines right above `pub const NAME`.
fn doc_of(source: &str, name: &str) -> String {
    let lines: Vec<&str> = source.lines().collect();
    let at = lines
        .iter()
        .position(|l| l.starts_with(&format!("pub const {name}:")))
        .unwrap_or_else(|| panic!("limits.rs has no `pub const {name}`"));
    let mut doc = Vec::new();
    for l in lines[..at].iter().rev() {
        match l.trim().strip_prefix("///") {
            Some(text) => doc.push(text.trim()),
            None => break,
        }
    }
    doc.reverse();
    let text = doc.join(" ").replace('|', "\\|");
    let text = text.replace("[`", "`").replace("`]", "`");
    match text.find(". ") {
        Some(end) => text[..=end].trim().to_owned(),
        None => text,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weak_tokens_are_named_and_random_ones_pass() {
        assert!(token_weakness("a").unwrap().contains("1 characters"));
        assert!(token_weakness("aaaaaaaaaaaaaaaaaaaaaaaa")
            .unwrap()
            .contains("0 bits"));
        assert!(token_weakness("abababababababababababab").is_some());
        // 32 hex characters (128 random bits) pass; so does the test suite's token.
        assert_eq!(token_weakness("3f9a1c07e4b2d85b6a0e91c4f27d3b58"), None);
        assert_eq!(token_weakness("test-token-0123456789abcdef"), None);
        let bits = token_bits("3f9a1c07e4b2d85b6a0e91c4f27d3b58");
        assert!((100.0..=128.0).contains(&bits), "{bits}");
    }

    #[test]
    fn every_limit_is_in_the_table_and_the_readme_shows_the_table() {
        let source = include_str!("limits.rs");
        let declared = source
            .lines()
            .filter(|l| l.starts_with("pub const "))
            .count();
        assert_eq!(
            all().len(),
            declared,
            "a `pub const` in limits.rs is missing from all()"
        );
        assert_eq!(MAX_REQUEST_BODY_BYTES.shown(true), "1 MiB (1,048,576)");
        assert_eq!(MAX_ARRAY_ELEMENTS.shown(false), "67,108,864 (2^26)");
        assert_eq!(MAX_SCAN_S.shown(false), "604,800");
        assert_eq!(MIN_SCAN_DWELL_S.shown(false), "1e-3");
        let table = markdown_table();
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../README.md");
        let readme = std::fs::read_to_string(path).unwrap();
        let (begin, end) = ("<!-- limits:begin -->\n", "<!-- limits:end -->");
        let (Some(a), Some(b)) = (readme.find(begin), readme.find(end)) else {
            panic!("README.md has no {begin:?} ... {end:?} block; put this there:\n{table}");
        };
        let shown = &readme[a + begin.len()..b];
        if shown != table {
            if std::env::var_os("ALLPHOTONS_UPDATE_DOCS").is_some() {
                let fresh = format!("{}{table}{}", &readme[..a + begin.len()], &readme[b..]);
                std::fs::write(path, fresh).unwrap();
                return;
            }
            panic!(
                "README.md's limits table differs from config/src/limits.rs; rerun with \
                 ALLPHOTONS_UPDATE_DOCS=1 to rewrite it, or put this there:\n{table}"
            );
        }
    }
}
