//! The SPAD camera's USB bulk frame format and control packets.
//!
//! **This is our own documented format, modelled on the public Photon Force PF32 layout**
//! (`docs/protocols.md` E.4 [C], as consumed by Meta's pando): the PF32's own link is an
//! Opal Kelly FrontPanel module reachable only through the vendor library (E.1 [C]/[I]), so
//! its raw USB protocol is not public. A vendor-library backend would sit behind the same
//! [`crate::device::SpadCamera`] trait and hand over frames of this layout.
//!
//! Frame (one bulk IN transfer, little-endian):
//!
//! | part | size | content |
//! |---|---|---|
//! | pixels | rows_enabled x 32 x (1 or 2) | enabled rows only, row-major, 32 pixels per row (E.4 [C]); 16-bit packing: u16 words carrying a 10-bit TDC code, upper 6 bits zero; 8-bit packing: one byte per pixel (E.3 [C]) |
//! | footer (optional) | 16 | u16 reserved, u16 reserved, u32 frame_count, u16 scanner_status, u16 x, u16 y, u16 z (E.4 [C]; byte order [I] little-endian) |
//!
//! Pixel value 0 means "no photon in this frame"; TDC codes are reverse start-stop, so the
//! photon's time before the next laser sync is code x LSB (E.3 [C], LSB 50-55 ps [I]).
//!
//! Control packets (bulk OUT, 8 bytes, ours): `'A' 'P' opcode 0 arg:u32`.

use crate::error::{Error, Result};

/// Sensor width and height (E.4 [C]).
pub const SIZE: usize = 32;
/// Pixels per full frame.
pub const PIXELS: usize = SIZE * SIZE;
/// TDC codes of the 10-bit firmware (E.3 [I] 1024).
pub const TDC_CODES: usize = 1024;
/// Footer length (`NO_OF_BYTES_PER_POSITIONAL_FOOTER`, E.2 [C]).
pub const FOOTER_LEN: usize = 16;
/// Bulk OUT endpoint for control packets (ours).
pub const EP_OUT: u8 = 0x02;
/// Bulk IN endpoint for frames (ours).
pub const EP_IN: u8 = 0x81;

/// Bytes per pixel on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Packing {
    /// One byte per pixel (the faster 8-bit firmware, E.3 [C]).
    Bits8,
    /// One u16 per pixel carrying a 10-bit code.
    Bits16,
}

impl Packing {
    /// Bytes per pixel.
    pub fn bytes(self) -> usize {
        match self {
            Packing::Bits8 => 1,
            Packing::Bits16 => 2,
        }
    }
}

/// Which rows are read out: bit r set = row r enabled. Disabled rows are omitted from the
/// frame (E.4 [C]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct RowMask(pub u32);

impl RowMask {
    /// All 32 rows.
    pub const ALL: RowMask = RowMask(u32::MAX);

    /// Rows `first..first + count` (clipped to the sensor).
    pub fn rows(first: usize, count: usize) -> RowMask {
        let mut m = 0u32;
        for r in first..(first + count).min(SIZE) {
            m |= 1 << r;
        }
        RowMask(m)
    }

    /// Number of enabled rows.
    pub fn count(self) -> usize {
        self.0.count_ones() as usize
    }

    /// Whether row `r` is enabled.
    pub fn contains(self, r: usize) -> bool {
        r < SIZE && self.0 & (1 << r) != 0
    }
}

/// The layout frames arrive in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct FrameFormat {
    /// Pixel packing.
    pub packing: Packing,
    /// Enabled rows.
    pub rows: RowMask,
    /// Whether the 16-byte footer follows the pixels.
    pub footer: bool,
}

impl FrameFormat {
    /// Full frame, 16-bit, with footer.
    pub const FULL16: FrameFormat = FrameFormat {
        packing: Packing::Bits16,
        rows: RowMask::ALL,
        footer: true,
    };

    /// Bytes of one frame on the wire.
    pub fn frame_len(&self) -> usize {
        self.rows.count() * SIZE * self.packing.bytes() + if self.footer { FOOTER_LEN } else { 0 }
    }
}

/// The 16-byte positional footer (E.4 [C]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Footer {
    /// Frame counter; gaps mean dropped frames (pando uses it so, E.4 [C]).
    pub frame_count: u32,
    /// Scanner status.
    pub scanner_status: u16,
    /// Marker x.
    pub x: u16,
    /// Marker y.
    pub y: u16,
    /// Marker z.
    pub z: u16,
}

impl Footer {
    /// The 16 footer bytes.
    pub fn to_bytes(&self) -> [u8; FOOTER_LEN] {
        let mut b = [0u8; FOOTER_LEN];
        b[4..8].copy_from_slice(&self.frame_count.to_le_bytes());
        b[8..10].copy_from_slice(&self.scanner_status.to_le_bytes());
        b[10..12].copy_from_slice(&self.x.to_le_bytes());
        b[12..14].copy_from_slice(&self.y.to_le_bytes());
        b[14..16].copy_from_slice(&self.z.to_le_bytes());
        b
    }

    /// Decodes 16 footer bytes (the reserved words are ignored).
    pub fn from_bytes(b: &[u8; FOOTER_LEN]) -> Footer {
        let u16_at = |i: usize| u16::from_le_bytes([b[i], b[i + 1]]);
        Footer {
            frame_count: u32::from_le_bytes([b[4], b[5], b[6], b[7]]),
            scanner_status: u16_at(8),
            x: u16_at(10),
            y: u16_at(12),
            z: u16_at(14),
        }
    }
}

/// One decoded frame: a full 32 x 32 image, row-major, disabled rows zero.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    /// Pixel values (TDC code or count; 0 = no photon), index = row x 32 + column.
    pub pixels: Vec<u16>,
    /// The footer, when the format has one.
    pub footer: Option<Footer>,
}

impl Frame {
    /// An empty frame.
    pub fn empty() -> Frame {
        Frame {
            pixels: vec![0; PIXELS],
            footer: None,
        }
    }

    /// Encodes in `format` (disabled rows are left out; 8-bit packing keeps the low byte).
    pub fn encode(&self, format: &FrameFormat, out: &mut Vec<u8>) {
        for r in (0..SIZE).filter(|&r| format.rows.contains(r)) {
            for &v in &self.pixels[r * SIZE..(r + 1) * SIZE] {
                match format.packing {
                    Packing::Bits8 => out.push(v as u8),
                    Packing::Bits16 => out.extend_from_slice(&v.to_le_bytes()),
                }
            }
        }
        if format.footer {
            out.extend_from_slice(&self.footer.unwrap_or_default().to_bytes());
        }
    }

    /// Decodes one bulk transfer in `format`.
    ///
    /// A length other than [`FrameFormat::frame_len`] or a 16-bit word above 1023 is a
    /// `Protocol` error carrying the first bytes of the transfer.
    pub fn decode(format: &FrameFormat, bytes: &[u8]) -> Result<Frame> {
        let mut frame = Frame::empty();
        frame.decode_into(format, bytes)?;
        Ok(frame)
    }

    /// As [`Frame::decode`], reusing this frame's storage.
    pub fn decode_into(&mut self, format: &FrameFormat, bytes: &[u8]) -> Result<()> {
        self.pixels.resize(PIXELS, 0);
        self.footer = decode_pixels(format, bytes, &mut self.pixels)?;
        Ok(())
    }
}

/// Frames read together, stored back to back in one buffer that is reused from read to read
/// (the ingest hot path allocates nothing per frame).
///
/// Frame `i` occupies `pixels()[i * PIXELS..(i + 1) * PIXELS]`, row-major, disabled rows zero,
/// exactly as [`Frame::pixels`].
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct FrameBatch {
    pixels: Vec<u16>,
    footers: Vec<Option<Footer>>,
}

/// One frame of a [`FrameBatch`], borrowed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameRef<'a> {
    /// Pixel values (TDC code or count; 0 = no photon), index = row x 32 + column.
    pub pixels: &'a [u16],
    /// The footer, when the format has one.
    pub footer: Option<Footer>,
}

impl FrameBatch {
    /// An empty batch with room for `frames` frames.
    pub fn with_capacity(frames: usize) -> FrameBatch {
        FrameBatch {
            pixels: Vec::with_capacity(frames * PIXELS),
            footers: Vec::with_capacity(frames),
        }
    }

    /// Frames in the batch.
    pub fn len(&self) -> usize {
        self.footers.len()
    }

    /// Whether the batch holds no frame.
    pub fn is_empty(&self) -> bool {
        self.footers.is_empty()
    }

    /// Empties the batch, keeping its storage.
    pub fn clear(&mut self) {
        self.pixels.clear();
        self.footers.clear();
    }

    /// Appends an all-zero frame with `footer` and returns its pixels to be filled.
    pub fn push_zeroed(&mut self, footer: Option<Footer>) -> &mut [u16] {
        let at = self.pixels.len();
        self.pixels.resize(at + PIXELS, 0);
        self.footers.push(footer);
        &mut self.pixels[at..]
    }

    /// Appends a copy of `pixels` (at most [`PIXELS`] values; missing ones are zero).
    pub fn push(&mut self, pixels: &[u16], footer: Option<Footer>) {
        let n = pixels.len().min(PIXELS);
        let at = self.pixels.len();
        self.pixels.extend_from_slice(&pixels[..n]);
        self.pixels.resize(at + PIXELS, 0);
        self.footers.push(footer);
    }

    /// Removes the last frame (a frame whose filling failed).
    pub fn pop(&mut self) {
        if self.footers.pop().is_some() {
            self.pixels.truncate(self.footers.len() * PIXELS);
        }
    }

    /// The pixels of the last frame.
    ///
    /// # Panics
    /// If the batch is empty.
    pub fn last_mut(&mut self) -> &mut [u16] {
        let at = (self.len() - 1) * PIXELS;
        &mut self.pixels[at..]
    }

    /// Sets the footer of the last frame.
    pub fn set_last_footer(&mut self, footer: Option<Footer>) {
        if let Some(f) = self.footers.last_mut() {
            *f = footer;
        }
    }

    /// Frame `i`.
    ///
    /// # Panics
    /// If `i >= len()`.
    pub fn frame(&self, i: usize) -> FrameRef<'_> {
        FrameRef {
            pixels: &self.pixels[i * PIXELS..(i + 1) * PIXELS],
            footer: self.footers[i],
        }
    }

    /// The frames in order.
    pub fn iter(&self) -> impl ExactSizeIterator<Item = FrameRef<'_>> + '_ {
        self.pixels
            .chunks_exact(PIXELS)
            .zip(&self.footers)
            .map(|(pixels, &footer)| FrameRef { pixels, footer })
    }

    /// Every frame's pixels, back to back.
    pub fn pixels(&self) -> &[u16] {
        &self.pixels
    }

    /// The frames as owned [`Frame`]s (allocates; not for the hot path).
    pub fn to_frames(&self) -> Vec<Frame> {
        self.iter()
            .map(|f| Frame {
                pixels: f.pixels.to_vec(),
                footer: f.footer,
            })
            .collect()
    }

    /// Decodes one bulk transfer in `format` and appends it; a bad transfer (see
    /// [`Frame::decode`]) appends nothing.
    pub fn push_decoded(&mut self, format: &FrameFormat, bytes: &[u8]) -> Result<()> {
        let footer = decode_pixels(format, bytes, self.push_zeroed(None));
        match footer {
            Ok(f) => {
                self.set_last_footer(f);
                Ok(())
            }
            Err(e) => {
                self.pop();
                Err(e)
            }
        }
    }
}

/// Decodes one bulk transfer's pixels into `dst` (the [`PIXELS`] values of a full frame,
/// disabled rows set to zero) and returns its footer. See [`Frame::decode`] for the errors.
fn decode_pixels(format: &FrameFormat, bytes: &[u8], dst: &mut [u16]) -> Result<Option<Footer>> {
    let head = || bytes[..bytes.len().min(32)].to_vec();
    if bytes.len() != format.frame_len() {
        return Err(Error::Protocol {
            reason: format!(
                "SPAD frame is {} bytes, the format needs {}",
                bytes.len(),
                format.frame_len()
            ),
            bytes: head(),
        });
    }
    let bpp = format.packing.bytes();
    let mut at = 0;
    let mut bad = 0u16;
    for (r, dst) in dst.chunks_exact_mut(SIZE).take(SIZE).enumerate() {
        if !format.rows.contains(r) {
            dst.fill(0);
            continue;
        }
        let src = &bytes[at..at + SIZE * bpp];
        at += SIZE * bpp;
        match format.packing {
            Packing::Bits8 => {
                for (d, &s) in dst.iter_mut().zip(src) {
                    *d = u16::from(s);
                }
            }
            Packing::Bits16 => {
                for (d, s) in dst.iter_mut().zip(src.chunks_exact(2)) {
                    let v = u16::from_le_bytes([s[0], s[1]]);
                    bad |= v;
                    *d = v;
                }
            }
        }
    }
    if format.packing == Packing::Bits16 && bad >= TDC_CODES as u16 {
        return Err(Error::Protocol {
            reason: "SPAD 16-bit word above the 10-bit TDC range".into(),
            bytes: head(),
        });
    }
    Ok(format.footer.then(|| {
        let mut f = [0u8; FOOTER_LEN];
        f.copy_from_slice(&bytes[at..at + FOOTER_LEN]);
        Footer::from_bytes(&f)
    }))
}

/// Distance between two pixels' histograms in the storage: 1024 bins plus one cache line of
/// padding. With a 4 KiB stride every pixel's bin k would map to the same cache set, and
/// sparse frames (all hitting bin 0) ran 2x slower in `bench spad`.
const STRIDE: usize = TDC_CODES + 16;

/// Per-pixel histograms of TDC codes, read with [`Histogram::get`] / [`Histogram::pixel`].
///
/// Bin 0 of each pixel counts the frames in which that pixel saw no photon (code 0), which
/// pile-up correction needs; `photons` counts only the non-zero codes.
#[derive(Debug, Clone)]
pub struct Histogram {
    counts: Vec<u32>,
    /// Photons added (non-zero pixel values).
    pub photons: u64,
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram {
            counts: vec![0; PIXELS * STRIDE],
            photons: 0,
        }
    }
}

/// Adds one code per pixel, branch-free: `codes` yields one code per pixel in order.
fn accumulate(counts: &mut [u32], codes: impl Iterator<Item = u16>) -> u64 {
    let mut photons = 0u64;
    for (bins, c) in counts.chunks_exact_mut(STRIDE).zip(codes) {
        // A fixed-size view lets the masked index go without a bounds check.
        let bins: &mut [u32; STRIDE] = bins.try_into().expect("chunks are STRIDE long");
        let c = usize::from(c) & (TDC_CODES - 1);
        bins[c] += 1;
        photons += u64::from(c != 0);
    }
    photons
}

impl Histogram {
    /// The count of `code` at `pixel` (row x 32 + column).
    ///
    /// # Panics
    /// If `pixel >= PIXELS` or `code >= TDC_CODES`.
    pub fn get(&self, pixel: usize, code: usize) -> u32 {
        assert!(code < TDC_CODES, "TDC code {code} out of range");
        self.counts[pixel * STRIDE + code]
    }

    /// The 1024 bins of `pixel`.
    ///
    /// # Panics
    /// If `pixel >= PIXELS`.
    pub fn pixel(&self, pixel: usize) -> &[u32] {
        &self.counts[pixel * STRIDE..pixel * STRIDE + TDC_CODES]
    }

    /// Sum over all bins (photons plus empty pixel-frames).
    pub fn total(&self) -> u64 {
        self.counts.iter().map(|&c| u64::from(c)).sum()
    }

    /// Adds one decoded frame (values are taken modulo [`TDC_CODES`]).
    pub fn add(&mut self, frame: &Frame) {
        self.photons += accumulate(&mut self.counts, frame.pixels.iter().copied());
    }

    /// Decodes a full-frame 16-bit transfer (footer optional) straight into the histogram:
    /// the hot path, no intermediate frame. Length and range are checked first, so a bad
    /// frame changes nothing.
    pub fn add_raw16(&mut self, bytes: &[u8]) -> Result<()> {
        let need = PIXELS * 2;
        if bytes.len() != need && bytes.len() != need + FOOTER_LEN {
            return Err(Error::protocol(
                "SPAD full 16-bit frame has the wrong length",
                &bytes[..bytes.len().min(32)],
            ));
        }
        let words = &bytes[..need];
        // Range check (a cheap OR reduction over 2 KiB).
        let or = words
            .chunks_exact(2)
            .fold(0u16, |acc, w| acc | u16::from_le_bytes([w[0], w[1]]));
        if usize::from(or) >= TDC_CODES {
            return Err(Error::protocol(
                "SPAD 16-bit word above the 10-bit TDC range",
                &bytes[..32],
            ));
        }
        self.photons += accumulate(
            &mut self.counts,
            words
                .chunks_exact(2)
                .map(|w| u16::from_le_bytes([w[0], w[1]])),
        );
        Ok(())
    }
}

/// Camera modes (values as the PF32 `PF32_mode` enum, E.2 [C]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Mode {
    /// Photon counting: pixel values are counts.
    Counting,
    /// TCSPC with the laser's SYNC as TDC stop: pixel values are TDC codes.
    Timing,
}

impl Mode {
    fn code(self) -> u32 {
        match self {
            Mode::Counting => 0,
            Mode::Timing => 1,
        }
    }
}

/// A control packet to the camera (ours; see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Control {
    /// Set the mode.
    SetMode(Mode),
    /// Frame period in microseconds.
    SetExposureUs(u32),
    /// Enabled rows.
    SetRows(RowMask),
    /// Packing and footer.
    SetFormat {
        /// Pixel packing.
        packing: Packing,
        /// Whether frames carry the footer.
        footer: bool,
    },
    /// Start streaming frames.
    Start,
    /// Stop streaming.
    Stop,
}

impl Control {
    /// Packet length.
    pub const LEN: usize = 8;

    /// The 8 packet bytes.
    pub fn to_bytes(self) -> [u8; Self::LEN] {
        let (op, arg) = match self {
            Control::SetMode(m) => (0x01, m.code()),
            Control::SetExposureUs(us) => (0x02, us),
            Control::SetRows(r) => (0x03, r.0),
            Control::SetFormat { packing, footer } => (
                0x04,
                match packing {
                    Packing::Bits8 => 8,
                    Packing::Bits16 => 16,
                } | if footer { 0x100 } else { 0 },
            ),
            Control::Start => (0x10, 0),
            Control::Stop => (0x11, 0),
        };
        let a = arg.to_le_bytes();
        [b'A', b'P', op, 0, a[0], a[1], a[2], a[3]]
    }

    /// Decodes a packet (for fakes and round trips).
    pub fn decode(b: &[u8]) -> Result<Control> {
        let bad = |why: &str| Error::protocol(format!("SPAD control packet {why}"), b);
        let [b'A', b'P', op, 0, a0, a1, a2, a3] = *b else {
            return Err(bad("is not 'A' 'P' op 0 arg"));
        };
        let arg = u32::from_le_bytes([a0, a1, a2, a3]);
        Ok(match (op, arg) {
            (0x01, 0) => Control::SetMode(Mode::Counting),
            (0x01, 1) => Control::SetMode(Mode::Timing),
            (0x02, us) => Control::SetExposureUs(us),
            (0x03, m) => Control::SetRows(RowMask(m)),
            (0x04, f) if f & !0x1FF == 0 && matches!(f & 0xFF, 8 | 16) => Control::SetFormat {
                packing: if f & 0xFF == 8 {
                    Packing::Bits8
                } else {
                    Packing::Bits16
                },
                footer: f & 0x100 != 0,
            },
            (0x10, 0) => Control::Start,
            (0x11, 0) => Control::Stop,
            _ => return Err(bad("has an unknown opcode or argument")),
        })
    }
}
