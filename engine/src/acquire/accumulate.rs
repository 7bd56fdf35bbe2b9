//! Frames to histogram increments: the ingest hot path.
//!
//! Every frame read from the camera is summed into a dense (rows, columns, bins) increment
//! that the session appends to the run every increment interval ([`Accumulator::take`]), and
//! into the cumulative histogram the live reconstruction reads.
//!
//! Two kernels add a timing-mode frame, chosen per frame from the fill of the previous one
//! (frames of one run have similar fills, so the choice is predictable):
//! - [`add_lanes`]: chunks of 16 pixels; an empty chunk is skipped, every pixel of the others
//!   is added without a branch, empty or out-of-window pixels into one sink cell per lane (16
//!   sinks, so consecutive misses do not wait on each other's store). Fastest for nearly empty
//!   frames and for nearly full ones.
//! - [`add_set_bits`]: a bit mask of the pixels with a photon, then one add per set bit of
//!   each 64-pixel word. Fastest in between (about 1 % to 50 % of the pixels fire: at 10 %
//!   ~400 ns per frame against ~950 ns for the branch-free kernel).
//!
//! Both give the same histogram and counters (tested against a plain reference loop below).

use std::time::Instant;

use allphotons_config::limits::MAX_BATCH_DETECTIONS;
use allphotons_drivers::codec::spad::{FrameRef, Mode, RowMask, PIXELS, SIZE, TDC_CODES};

use super::TimeWindow;
use allphotons_runstore::record::{Counts, FrameGap, HistogramIncrement, PhotonBatch};

/// Pixels per kernel chunk (32 bytes of 16-bit values).
const LANES: usize = 16;
/// Between these fills (pixels with a photon in the last frame) the set-bit kernel is used:
/// measured crossovers near 0.8 % and 50 % of the pixels.
const SET_BITS_FILL: [usize; 2] = [PIXELS / 128, PIXELS / 2];

/// The histogram being built and where it goes.
#[derive(Debug)]
pub(super) struct Accumulator {
    pub(super) window: TimeWindow,
    /// The pending increment: `cells()` counts, then [`LANES`] sink cells.
    increment: Vec<u32>,
    increment_frames: u64,
    first_frame: Option<u64>,
    pub(super) cumulative: Vec<f64>,
    pub(super) photons: u64,
    pub(super) outside: u64,
    pub(super) frames: u64,
    last_counter: Option<u32>,
    pub(super) dropped: u64,
    /// Pixels with a photon in the last frame (picks the kernel).
    last_fill: usize,
    /// When the oldest frame not yet posted to the live worker arrived.
    pub(super) oldest_unposted: Option<Instant>,
    /// When the newest frame arrived.
    pub(super) newest_frame: Option<Instant>,
    /// Photon mode: the detections of the pending increment.
    photon_batch: Option<PhotonBatch>,
    /// Photon mode: detections kept so far.
    pub(super) detections: u64,
}

impl Accumulator {
    pub(super) fn new(window: TimeWindow, mode: Mode) -> Self {
        let bins = match mode {
            Mode::Timing => window.bins,
            _ => 1,
        };
        let cells = SIZE * SIZE * bins;
        Self {
            window: TimeWindow { bins, ..window },
            increment: vec![0; cells + LANES],
            increment_frames: 0,
            first_frame: None,
            cumulative: vec![0.0; cells],
            photons: 0,
            outside: 0,
            frames: 0,
            last_counter: None,
            dropped: 0,
            last_fill: 0,
            oldest_unposted: None,
            newest_frame: None,
            photon_batch: None,
            detections: 0,
        }
    }

    /// Photon mode: keeps every detection from now on (timing mode frames only).
    pub(super) fn keep_photons(&mut self) {
        self.photon_batch = Some(empty_batch());
    }

    /// Whether the pending increment holds [`MAX_BATCH_DETECTIONS`] photons (take it now).
    pub(super) fn photons_full(&self) -> bool {
        self.photon_batch
            .as_ref()
            .is_some_and(|b| b.len() >= MAX_BATCH_DETECTIONS)
    }

    fn cells(&self) -> usize {
        self.cumulative.len()
    }

    /// Adds a frame; returns a frame gap record if the counter jumped.
    pub(super) fn add(
        &mut self,
        frame: FrameRef<'_>,
        mode: Mode,
        rows: RowMask,
    ) -> Option<FrameGap> {
        let mut gap = None;
        let counter = frame.footer.map(|f| f.frame_count);
        if let (Some(c), Some(last)) = (counter, self.last_counter) {
            let missing = u64::from(c.wrapping_sub(last).wrapping_sub(1));
            if missing > 0 {
                self.dropped += missing;
                gap = Some(FrameGap {
                    after_frame: u64::from(last),
                    missing,
                });
            }
        }
        if counter.is_some() {
            self.last_counter = counter;
        }
        let this = counter.map_or(self.frames, u64::from);
        let first = *self.first_frame.get_or_insert(this);
        let Some(pixels) = frame.pixels.get(..PIXELS) else {
            // A frame is always PIXELS long (FrameBatch, Frame); a short one adds nothing.
            return gap;
        };
        match mode {
            Mode::Timing => {
                let kernel = if (SET_BITS_FILL[0]..SET_BITS_FILL[1]).contains(&self.last_fill) {
                    add_set_bits
                } else {
                    add_lanes
                };
                let sums = kernel(&mut self.increment, pixels, rows, self.window);
                if let Some(batch) = self.photon_batch.as_mut() {
                    // The frame counter's distance from the increment's first frame (u32
                    // arithmetic, as the counter wraps).
                    let offset = (this as u32).wrapping_sub(first as u32);
                    let flags = frame.footer.map_or(0, |f| f.scanner_status);
                    let before = batch.len();
                    keep_detections(batch, pixels, rows, offset, flags);
                    self.detections += (batch.len() - before) as u64;
                }
                self.last_fill = sums.fired;
                self.photons += sums.inside;
                self.outside += sums.fired as u64 - sums.inside;
            }
            // In counting mode a pixel value is a count, all of it kept.
            _ => self.photons += add_counts(&mut self.increment, pixels, rows).inside,
        }
        self.frames += 1;
        self.increment_frames += 1;
        gap
    }

    /// Takes the pending increment as a record, with its detections in photon mode (None if
    /// no frame since the last one).
    pub(super) fn take(&mut self) -> Option<(HistogramIncrement, Option<PhotonBatch>)> {
        if self.increment_frames == 0 {
            return None;
        }
        let cells = self.cells();
        // The sinks hold empty and out-of-window pixels; they are not data.
        self.increment[cells..].fill(0);
        let increment = &self.increment[..cells];
        let nonzero = increment.iter().filter(|&&c| c > 0).count();
        for (c, &v) in self.cumulative.iter_mut().zip(increment) {
            *c += f64::from(v);
        }
        // A sparse pair costs about twice a dense cell.
        let counts = if nonzero * 2 < cells {
            let pairs = increment
                .iter()
                .enumerate()
                .filter(|(_, &c)| c > 0)
                .map(|(i, &c)| (i as u32, c))
                .collect();
            Counts::Sparse(pairs)
        } else {
            Counts::Dense(increment.to_vec())
        };
        self.increment.fill(0);
        let inc = HistogramIncrement {
            first_frame: self.first_frame.take().unwrap_or(0),
            frames: self.increment_frames,
            rows: SIZE as u32,
            cols: SIZE as u32,
            bins: self.window.bins as u32,
            counts,
        };
        self.increment_frames = 0;
        let photons = self.photon_batch.as_mut().map(|b| {
            let mut taken = std::mem::replace(b, empty_batch());
            taken.first_frame = inc.first_frame;
            taken.frames = inc.frames;
            taken
        });
        Some((inc, photons))
    }
}

fn empty_batch() -> PhotonBatch {
    PhotonBatch {
        first_frame: 0,
        frames: 0,
        rows: SIZE as u32,
        cols: SIZE as u32,
        codes: TDC_CODES as u32,
        frame: Vec::new(),
        pixel: Vec::new(),
        code: Vec::new(),
        flags: Vec::new(),
    }
}

/// Photon mode: appends every photon of a timing-mode frame in enabled rows (pixel value
/// non-zero: its TDC code), inside the histogram's window or not. A value beyond the TDC's
/// [`TDC_CODES`] is no code the 10-bit firmware sends and is not kept (the histogram counts it
/// outside its window, as any code past its bins).
fn keep_detections(batch: &mut PhotonBatch, pixels: &[u16], rows: RowMask, frame: u32, flags: u16) {
    for (c, chunk) in pixels.chunks_exact(LANES).enumerate() {
        if chunk.iter().fold(0, |a, &v| a | v) == 0 || !chunk_enabled(rows, c) {
            continue;
        }
        for (j, &v) in chunk.iter().enumerate() {
            if v != 0 && usize::from(v) < TDC_CODES {
                batch.frame.push(frame);
                batch.pixel.push((c * LANES + j) as u16);
                batch.code.push(v);
                batch.flags.push(flags);
            }
        }
    }
}

/// What one frame added.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Sums {
    /// Pixels with a non-zero value (in enabled rows).
    fired: usize,
    /// Photons kept: timing mode, those inside the window; counting mode, the summed counts.
    inside: u64,
}

/// Whether chunk `c` (of [`LANES`] pixels) lies in an enabled row.
#[inline]
fn chunk_enabled(rows: RowMask, c: usize) -> bool {
    rows == RowMask::ALL || rows.contains(c * LANES / SIZE)
}

/// The branch-free kernel (see the module docs). `increment` ends with [`LANES`] sinks.
fn add_lanes(increment: &mut [u32], pixels: &[u16], rows: RowMask, window: TimeWindow) -> Sums {
    let bins = window.bins;
    let zero = i32::from(window.zero_code);
    let sink = increment.len() - LANES;
    let (mut fired, mut inside) = (0usize, 0u64);
    for (c, chunk) in pixels.chunks_exact(LANES).enumerate() {
        let chunk: &[u16; LANES] = chunk.try_into().expect("chunks are LANES long");
        if chunk.iter().fold(0, |a, &v| a | v) == 0 || !chunk_enabled(rows, c) {
            continue;
        }
        let base = c * LANES;
        for (j, &v) in chunk.iter().enumerate() {
            let b = zero - i32::from(v);
            let kept = v != 0 && (b as u32) < bins as u32;
            let cell = if kept {
                (base + j) * bins + b as usize
            } else {
                sink + j
            };
            increment[cell] += 1;
            inside += u64::from(kept);
            fired += usize::from(v != 0);
        }
    }
    Sums { fired, inside }
}

/// The set-bit kernel (see the module docs). `increment` ends with [`LANES`] sinks.
fn add_set_bits(increment: &mut [u32], pixels: &[u16], rows: RowMask, window: TimeWindow) -> Sums {
    const WORD: usize = 64;
    let bins = window.bins;
    let zero = i32::from(window.zero_code);
    let sink = increment.len() - LANES;
    // One bit per pixel with a photon, built 16 pixels at a time (that loop vectorises), then
    // one pass over the set bits of each 64-pixel word: one unpredictable loop exit per word
    // instead of one per chunk.
    let mut words = [0u64; PIXELS / WORD];
    for (c, chunk) in pixels.chunks_exact(LANES).enumerate() {
        let chunk: &[u16; LANES] = chunk.try_into().expect("chunks are LANES long");
        let mut m = 0u64;
        for (j, &v) in chunk.iter().enumerate() {
            m |= u64::from(v != 0) << j;
        }
        words[c * LANES / WORD] |= m << (c * LANES % WORD);
    }
    if rows != RowMask::ALL {
        // A word covers two rows: row 2w in its low half, row 2w + 1 in its high half.
        for (w, word) in words.iter_mut().enumerate() {
            let half = |r: usize| {
                if rows.contains(r) {
                    u64::from(u32::MAX)
                } else {
                    0
                }
            };
            *word &= half(2 * w) | half(2 * w + 1) << 32;
        }
    }
    let (mut fired, mut inside) = (0usize, 0u64);
    for (w, &word) in words.iter().enumerate() {
        fired += word.count_ones() as usize;
        let mut m = word;
        while m != 0 {
            let p = w * WORD + m.trailing_zeros() as usize;
            m &= m - 1;
            let b = zero - i32::from(pixels[p]);
            let kept = (b as u32) < bins as u32;
            let cell = if kept {
                p * bins + b as usize
            } else {
                sink + p % LANES
            };
            increment[cell] += 1;
            inside += u64::from(kept);
        }
    }
    Sums { fired, inside }
}

/// Counting mode: a pixel value is a photon count, added to the pixel's single cell.
fn add_counts(increment: &mut [u32], pixels: &[u16], rows: RowMask) -> Sums {
    let (mut fired, mut inside) = (0usize, 0u64);
    for (c, chunk) in pixels.chunks_exact(LANES).enumerate() {
        if chunk.iter().fold(0, |a, &v| a | v) == 0 || !chunk_enabled(rows, c) {
            continue;
        }
        for (j, &v) in chunk.iter().enumerate() {
            increment[c * LANES + j] += u32::from(v);
            inside += u64::from(v);
            fired += usize::from(v != 0);
        }
    }
    Sums { fired, inside }
}

#[cfg(test)]
mod tests {
    use super::*;
    use allphotons_drivers::codec::spad::{Footer, FrameBatch};

    const WINDOW: TimeWindow = TimeWindow {
        zero_code: 600,
        bins: 64,
    };

    /// Frames where each pixel fires with probability `fill`, codes spread over a range wider
    /// than the window (so some photons fall outside it on both sides).
    fn frames(fill: f64, n: usize, seed: u64) -> FrameBatch {
        let mut s = seed | 1;
        let mut next = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        };
        let mut batch = FrameBatch::with_capacity(n);
        for k in 0..n {
            let px = batch.push_zeroed(Some(Footer {
                frame_count: k as u32,
                ..Footer::default()
            }));
            for v in px.iter_mut() {
                if (next() % 1_000_000) as f64 / 1e6 < fill {
                    *v = 520 + (next() % 100) as u16;
                }
            }
        }
        batch
    }

    /// The histogram cell of a pixel value: `Some(bin offset)` when it is a photon inside the
    /// window (reverse start-stop: bin = zero_code - value).
    #[inline]
    fn bin_of(v: u16, window: TimeWindow) -> Option<usize> {
        let b = i32::from(window.zero_code) - i32::from(v);
        (v != 0 && (b as u32) < window.bins as u32).then_some(b as usize)
    }

    /// The plain loop the kernels must agree with: (histogram, photons kept, photons outside).
    fn reference(batch: &FrameBatch, rows: RowMask) -> (Vec<u32>, u64, u64) {
        let mut h = vec![0u32; PIXELS * WINDOW.bins];
        let (mut kept, mut outside) = (0, 0);
        for f in batch.iter() {
            for (p, &v) in f.pixels.iter().enumerate() {
                if v == 0 || !rows.contains(p / SIZE) {
                    continue;
                }
                match bin_of(v, WINDOW) {
                    Some(b) => {
                        h[p * WINDOW.bins + b] += 1;
                        kept += 1;
                    }
                    None => outside += 1,
                }
            }
        }
        (h, kept, outside)
    }

    #[test]
    fn both_kernels_match_the_plain_loop_at_every_fill_and_with_disabled_rows() {
        for (fill, rows) in [
            (0.002, RowMask::ALL),
            (0.1, RowMask::ALL),
            (1.0, RowMask::ALL),
            (0.3, RowMask::rows(4, 20)),
        ] {
            let batch = frames(fill, 40, 7);
            let (want, kept, outside) = reference(&batch, rows);
            assert!(
                outside > 0 && kept > 0,
                "the case tests both sides of the window"
            );
            for kernel in [add_lanes, add_set_bits] {
                let mut inc = vec![0u32; PIXELS * WINDOW.bins + LANES];
                let (mut k, mut o) = (0, 0);
                for f in batch.iter() {
                    let s = kernel(&mut inc, f.pixels, rows, WINDOW);
                    k += s.inside;
                    o += s.fired as u64 - s.inside;
                }
                assert_eq!(&inc[..want.len()], &want[..], "fill {fill}");
                assert_eq!((k, o), (kept, outside), "fill {fill}");
            }
        }
    }

    #[test]
    fn the_accumulator_records_every_photon_and_each_gap_once() {
        let mut batch = frames(0.05, 30, 11);
        // Frames 10..13 lost on the link: the counter jumps from 9 to 13.
        let mut gapped = FrameBatch::with_capacity(30);
        for (k, f) in batch.iter().enumerate() {
            let count = if k < 10 { k } else { k + 3 } as u32;
            gapped.push(
                f.pixels,
                Some(Footer {
                    frame_count: count,
                    ..Footer::default()
                }),
            );
        }
        batch.clear();
        let (want, kept, outside) = reference(&gapped, RowMask::ALL);
        let mut acc = Accumulator::new(WINDOW, Mode::Timing);
        let gaps: Vec<FrameGap> = gapped
            .iter()
            .filter_map(|f| acc.add(f, Mode::Timing, RowMask::ALL))
            .collect();
        assert_eq!(
            gaps,
            vec![FrameGap {
                after_frame: 9,
                missing: 3
            }]
        );
        assert_eq!((acc.photons, acc.outside, acc.dropped), (kept, outside, 3));
        let (inc, photons) = acc.take().expect("frames were added");
        assert!(photons.is_none(), "no photons kept outside photon mode");
        assert_eq!((inc.first_frame, inc.frames), (0, 30));
        let dense = match inc.counts {
            Counts::Dense(d) => d,
            Counts::Sparse(pairs) => {
                let mut d = vec![0; want.len()];
                for (i, c) in pairs {
                    d[i as usize] = c;
                }
                d
            }
        };
        assert_eq!(dense, want);
        assert_eq!(acc.cumulative.iter().sum::<f64>(), kept as f64);
        assert!(acc.take().is_none(), "nothing pending after a take");
    }
}
