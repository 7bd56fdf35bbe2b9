//! The PTU replay camera (`[devices.spad] driver = "ptu-replay"`, `path = "FILE.ptu"`): a
//! PicoQuant PTU file's records streamed through the [`SpadCamera`] trait as if a camera were
//! taking them now, so an acquisition on it runs the same ingest path (frames, TDC codes,
//! the accumulator, the run store, the live reconstruction) as on the real camera.
//! `docs/ptu.md` ("Replay") describes the mapping for users.
//!
//! - **Records.** [`allphotons_files::ptu::PtuReader`], the reader `import ptu` uses: the
//!   header checked before anything it claims is allocated, records decoded one at a time
//!   (constant memory for any file length). Its errors (an undefined special record, a file
//!   that ends inside a record) name the file and the byte offset and end the run as `failed`
//!   after the frames before them were delivered.
//! - **Nanotime.** T3: the record's dtime. T2: the time tag minus the last sync's (PicoHarp
//!   T2: channel 0 records or `sync_channel`; the HydraHarp family's sync records); photons
//!   before the first sync have none and are dropped, as `import ptu` drops them.
//! - **TDC code.** `code = zero_code - nanotime / per_code`, `per_code = bin_ps / unit` (a whole
//!   number, checked on open; unit = the dtime unit in T3, the time-tag unit in T2). Codes
//!   count down like the camera's reverse start-stop codes, so the engine's time window
//!   (`bin = zero_code - code`) gives bin `nanotime / per_code`: the bin `import ptu` gives
//!   with `--bin-ps bin_ps`. A nanotime whose code would be below 1 (0 means "no photon") is
//!   dropped and counted ([`PtuReplay::beyond_codes`]).
//! - **Pixels.** Pixel `k` (row-major on the 32 x 32 sensor) holds channel `channels[k]`;
//!   without `channels`, pixel = channel field. Photons on other channels or disabled rows are
//!   dropped and counted ([`PtuReplay::unmapped`]).
//! - **Frames and pacing.** A frame holds the photons of one exposure (the acquisition's
//!   `exposure`) of file time, `time x MeasDesc_GlobalResolution`. The camera gives one code
//!   per pixel per frame, so a second photon on a pixel closes the frame early and opens the
//!   next one at that photon: no photon is lost or moved to another bin, only the frame count
//!   grows. Frame `k` is handed over once `(k + 1) x exposure / speed` has passed since
//!   `start`, so the run sees the file's photon rate (times `speed`). Empty exposures are
//!   empty frames, as a real camera sends them.
//! - **End.** Every `start` replays the file from its first record (each run gets the whole
//!   file). Once the last frame is handed over, `read_frames` returns
//!   [`DeviceError::EndOfData`], which the engine ends as `finished` with `stopped_by`
//!   `end_of_data`; a run shorter than the file stops at its duration as usual.
//!
//! Counting mode is refused: a PTU file holds arrival times, and the counting rig (scans) is
//! the simulated tag scene.

use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use allphotons_config::rig::ReplayMapping;
use allphotons_drivers::codec::spad::{
    Footer, FrameBatch, FrameFormat, Mode, RowMask, PIXELS, SIZE, TDC_CODES,
};
use allphotons_drivers::device::{Instrument, SpadCamera};
use allphotons_drivers::{Error as DeviceError, Result as DeviceResult};
use allphotons_files::ptu::{Event, PtuHeader, PtuReader, RecordType};
use allphotons_files::IoError;

/// Most record channel fields (the HydraHarp family's 6 bits).
const CHANNELS: usize = 64;

/// A file error as the drivers' error: the reader's text, which names the file and offset.
fn file_error(e: &IoError) -> DeviceError {
    DeviceError::Io {
        kind: std::io::ErrorKind::InvalidData,
        message: format!("PTU replay: {e}"),
    }
}

/// The PTU replay camera: see the module doc.
pub struct PtuReplay {
    path: PathBuf,
    mapping: ReplayMapping,
    header: PtuHeader,
    /// File units (dtime or time-tag) per TDC code step.
    per_code: u64,
    /// The pixel of each channel field (`None`: unmapped).
    pixel_of: [Option<u16>; CHANNELS],
    sync_channel: Option<u8>,
    rows: RowMask,
    exposure: Duration,
    stream: Option<Stream>,
    beyond_codes: u64,
    unmapped: u64,
    before_sync: u64,
}

impl std::fmt::Debug for PtuReplay {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PtuReplay")
            .field("path", &self.path)
            .field("record_type", &self.header.record_type)
            .field("records", &self.header.records)
            .field("streaming", &self.stream.is_some())
            .finish_non_exhaustive()
    }
}

/// One replay in progress (from `start` to `stop`).
struct Stream {
    reader: PtuReader<BufReader<File>>,
    started: Instant,
    /// Exposures completed so far (the next frame ends at `(exposure_index + 1) x exposure`).
    exposure_index: u64,
    /// A photon read but not yet placed: `(pixel, code, file time s)`.
    pending: Option<(usize, u16, f64)>,
    last_sync: Option<u64>,
    /// The reader has no more records (or failed: `error`).
    exhausted: bool,
    error: Option<DeviceError>,
    /// The next frame, built: its pixels and when it is due after `started`.
    ready: Option<Duration>,
    frame: Vec<u16>,
    frame_count: u32,
    /// Every frame has been handed over.
    done: bool,
}

impl PtuReplay {
    /// Opens `path` and checks it against `mapping`: the header (the reader's checks), the
    /// time step (`bin_ps` a whole multiple of the file's unit) and the sync channel (T2
    /// only). Nothing is streamed until [`SpadCamera::start`].
    pub fn open(path: &Path, mapping: &ReplayMapping) -> DeviceResult<Self> {
        Self::open_with_reader(path, mapping).map(|(me, _)| me)
    }

    /// As [`PtuReplay::open`], with the reader positioned at the first record.
    fn open_with_reader(
        path: &Path,
        mapping: &ReplayMapping,
    ) -> DeviceResult<(Self, PtuReader<BufReader<File>>)> {
        let reader = PtuReader::open(path).map_err(|e| file_error(&e))?;
        let header = reader.header().clone();
        let t3 = header.record_type.is_t3();
        let unit_ps = if t3 {
            header.resolution_s
        } else {
            header.global_resolution_s
        } * 1e12;
        let bin_ps = mapping.bin_ps.unwrap_or(unit_ps);
        let ratio = bin_ps / unit_ps;
        let per_code = ratio.round();
        if !(ratio.is_finite() && per_code >= 1.0 && (ratio - per_code).abs() <= 1e-6 * per_code) {
            return Err(DeviceError::Unavailable {
                what: format!(
                    "PTU replay: {}: bin_ps {bin_ps} is not a whole multiple of the file's \
                     resolution {unit_ps} ps; set [devices.spad] bin_ps to one",
                    path.display()
                ),
            });
        }
        // A sync period (T3) or time-tag unit (T2) of more than a second is no TCSPC file;
        // refusing it also keeps every record's time within what a Duration holds.
        if !(header.global_resolution_s > 0.0 && header.global_resolution_s <= 1.0) {
            return Err(DeviceError::Unavailable {
                what: format!(
                    "PTU replay: {}: MeasDesc_GlobalResolution is {} s, not a time unit in \
                     (0, 1] s; the records cannot be paced",
                    path.display(),
                    header.global_resolution_s
                ),
            });
        }
        let sync_channel = match (mapping.sync_channel, header.record_type) {
            (Some(c), _) if t3 => {
                return Err(DeviceError::Unavailable {
                    what: format!(
                        "PTU replay: {}: sync_channel {c} is for T2 files; T3 records time \
                         every photon from the sync already",
                        path.display()
                    ),
                })
            }
            (Some(c), _) => Some(c),
            (None, RecordType::PicoHarpT2) => Some(0),
            (None, _) => None,
        };
        let mut pixel_of = [None; CHANNELS];
        match &mapping.channels {
            Some(list) => {
                for (pixel, &c) in list.iter().enumerate().take(PIXELS) {
                    if let Some(slot) = pixel_of.get_mut(usize::from(c)) {
                        *slot = Some(pixel as u16);
                    }
                }
            }
            None => {
                for (c, slot) in pixel_of.iter_mut().enumerate() {
                    *slot = Some(c as u16);
                }
            }
        }
        let me = Self {
            path: path.to_owned(),
            mapping: mapping.clone(),
            header,
            per_code: per_code as u64,
            pixel_of,
            sync_channel,
            rows: RowMask::ALL,
            exposure: Duration::from_millis(1),
            stream: None,
            beyond_codes: 0,
            unmapped: 0,
            before_sync: 0,
        };
        Ok((me, reader))
    }

    /// The file's header, as read when opened (or at the last `start`).
    pub fn header(&self) -> &PtuHeader {
        &self.header
    }

    /// Photons of the last replay whose nanotime has no TDC code (below code 1).
    pub fn beyond_codes(&self) -> u64 {
        self.beyond_codes
    }

    /// Photons of the last replay on channels no pixel maps (or on disabled rows).
    pub fn unmapped(&self) -> u64 {
        self.unmapped
    }

    /// T2 photons of the last replay before the first sync (no nanotime).
    pub fn before_first_sync(&self) -> u64 {
        self.before_sync
    }

    fn idle(&self, what: &str) -> DeviceResult<()> {
        if self.stream.is_some() {
            Err(DeviceError::Unsupported {
                what: format!("{what} while streaming; stop first"),
            })
        } else {
            Ok(())
        }
    }

    /// The photon of a record, if it lands on a pixel with a code: `(pixel, code)`.
    fn place(&mut self, channel: u8, nanotime: u64) -> Option<(usize, u16)> {
        let Some(pixel) = self.pixel_of.get(usize::from(channel)).copied().flatten() else {
            self.unmapped += 1;
            return None;
        };
        let pixel = usize::from(pixel);
        if !self.rows.contains(pixel / SIZE) {
            self.unmapped += 1;
            return None;
        }
        let step = nanotime / self.per_code;
        let zero = u64::from(self.mapping.zero_code);
        if step >= zero {
            self.beyond_codes += 1;
            return None;
        }
        Some((pixel, (zero - step) as u16))
    }

    /// Builds the next frame into the stream's buffer and sets when it is due; marks the
    /// stream done when the file has no more frames.
    fn build(&mut self) {
        let exposure_s = self.exposure.as_secs_f64();
        let speed = self.mapping.speed;
        let global_s = self.header.global_resolution_s;
        let t3 = self.header.record_type.is_t3();
        let Some(mut s) = self.stream.take() else {
            return;
        };
        s.frame.iter_mut().for_each(|v| *v = 0);
        let frame_end = (s.exposure_index + 1) as f64 * exposure_s;
        let mut filled = false;
        let mut closed_at = None;
        loop {
            if let Some((pixel, code, time_s)) = s.pending {
                if time_s >= frame_end {
                    break;
                }
                if s.frame[pixel] != 0 {
                    // One code per pixel per frame: this frame ends at the second photon.
                    closed_at = Some(time_s);
                    break;
                }
                s.frame[pixel] = code;
                filled = true;
                s.pending = None;
            }
            if s.exhausted {
                break;
            }
            match s.reader.next() {
                None => s.exhausted = true,
                Some(Err(e)) => {
                    s.exhausted = true;
                    s.error = Some(file_error(&e));
                }
                Some(Ok(Event::Photon { channel, time, .. }))
                    if !t3 && Some(channel) == self.sync_channel =>
                {
                    s.last_sync = Some(time);
                }
                Some(Ok(Event::Sync { time })) => s.last_sync = Some(time),
                Some(Ok(Event::Photon {
                    channel,
                    time,
                    dtime,
                })) => {
                    let nanotime = if t3 {
                        Some(u64::from(dtime))
                    } else {
                        match s.last_sync {
                            Some(sync) => time.checked_sub(sync),
                            None => {
                                self.before_sync += 1;
                                None
                            }
                        }
                    };
                    if let Some((pixel, code)) = nanotime.and_then(|n| self.place(channel, n)) {
                        s.pending = Some((pixel, code, time as f64 * global_s));
                    }
                }
                Some(Ok(_)) => {}
            }
        }
        let due_s = match closed_at {
            // Closed by a second photon on a pixel: the same exposure goes on in the next.
            Some(t) => t,
            // The file ended with nothing more in this exposure: the last frame was the end.
            None if !filled && s.exhausted && s.pending.is_none() => {
                s.done = true;
                self.stream = Some(s);
                return;
            }
            None => {
                s.exposure_index += 1;
                frame_end
            }
        };
        // Never panics on a time the file makes absurd: such a frame is simply never due.
        s.ready =
            Some(Duration::try_from_secs_f64((due_s / speed).max(0.0)).unwrap_or(Duration::MAX));
        self.stream = Some(s);
    }
}

impl SpadCamera for PtuReplay {
    fn set_mode(&mut self, mode: Mode) -> DeviceResult<()> {
        self.idle("changing the mode")?;
        match mode {
            Mode::Timing => Ok(()),
            Mode::Counting => Err(DeviceError::Unsupported {
                what: "counting mode on a PTU replay (the file holds arrival times; replay it \
                       in timing mode)"
                    .into(),
            }),
        }
    }

    fn set_exposure(&mut self, exposure: Duration) -> DeviceResult<()> {
        self.idle("changing the exposure")?;
        if exposure.is_zero() {
            return Err(DeviceError::out_of_range(
                "PTU replay exposure (us)",
                0.0,
                1.0,
                f64::from(u32::MAX),
            ));
        }
        self.exposure = exposure;
        Ok(())
    }

    fn set_roi(&mut self, rows: RowMask) -> DeviceResult<()> {
        self.idle("changing the ROI")?;
        self.rows = rows;
        Ok(())
    }

    fn format(&self) -> FrameFormat {
        FrameFormat {
            rows: self.rows,
            ..FrameFormat::FULL16
        }
    }

    fn start(&mut self) -> DeviceResult<()> {
        debug_assert!(usize::from(self.mapping.zero_code) < TDC_CODES);
        // Read afresh: each run replays the whole file, and a file that changed since it was
        // opened is checked again (header and mapping).
        let (mut fresh, reader) = Self::open_with_reader(&self.path, &self.mapping)?;
        fresh.rows = self.rows;
        fresh.exposure = self.exposure;
        *self = fresh;
        self.stream = Some(Stream {
            reader,
            started: Instant::now(),
            exposure_index: 0,
            pending: None,
            last_sync: None,
            exhausted: false,
            error: None,
            ready: None,
            frame: vec![0; PIXELS],
            frame_count: 0,
            done: false,
        });
        Ok(())
    }

    fn stop(&mut self) -> DeviceResult<()> {
        self.stream = None;
        Ok(())
    }

    fn read_frames(
        &mut self,
        batch: &mut FrameBatch,
        max: usize,
        timeout: Duration,
    ) -> DeviceResult<usize> {
        batch.clear();
        let deadline = Instant::now() + timeout;
        loop {
            let Some(s) = self.stream.as_ref() else {
                return Err(DeviceError::Unsupported {
                    what: "reading frames while not streaming; start first".into(),
                });
            };
            if s.ready.is_none() && !s.done {
                self.build();
                continue;
            }
            let s = self.stream.as_mut().expect("checked above");
            match s.ready {
                Some(due) => {
                    let now = Instant::now();
                    let elapsed = now.duration_since(s.started);
                    if due <= elapsed {
                        let footer = Footer {
                            frame_count: s.frame_count,
                            ..Footer::default()
                        };
                        batch.push(&s.frame, Some(footer));
                        s.frame_count = s.frame_count.wrapping_add(1);
                        s.ready = None;
                        if batch.len() >= max.max(1) {
                            return Ok(batch.len());
                        }
                        continue;
                    }
                    if !batch.is_empty() {
                        return Ok(batch.len());
                    }
                    if now >= deadline {
                        return Err(DeviceError::Timeout {
                            waited_ms: timeout.as_millis() as u64,
                            attempts: 1,
                        });
                    }
                    std::thread::sleep((due - elapsed).min(deadline - now));
                }
                None => {
                    // Done: frames already taken are handed over first.
                    if !batch.is_empty() {
                        return Ok(batch.len());
                    }
                    if let Some(e) = s.error.take() {
                        // Reported once; a later read says the data ended.
                        return Err(e);
                    }
                    return Err(DeviceError::EndOfData {
                        what: format!(
                            "{}: all {} records replayed in {} frames",
                            self.path.display(),
                            self.header.records,
                            s.frame_count
                        ),
                    });
                }
            }
        }
    }

    fn dropped_frames(&self) -> u64 {
        0
    }
}

impl Instrument for PtuReplay {
    fn describe(&self) -> String {
        format!(
            "PTU replay of {} ({}, {} records, speed {})",
            self.path.display(),
            self.header.record_type.name(),
            self.header.records,
            self.mapping.speed
        )
    }
    fn as_spad_camera(&mut self) -> Option<&mut dyn SpadCamera> {
        Some(self)
    }
}

#[cfg(test)]
mod tests {
    //! PTU files written here byte by byte from PicoQuant's published layout (tags of 32-byte
    //! name, i32 index, u32 type, 8-byte value; records as little-endian u32), not by the
    //! reader, replayed through the camera trait as the ingest thread reads it.
    use super::*;

    /// A hand-built PTU file: header tags, `Header_End`, the records.
    fn ptu(
        code: u32,
        records_claimed: usize,
        global_s: f64,
        res_s: f64,
        records: &[u32],
    ) -> Vec<u8> {
        let mut b = b"PQTTTR\0\0".to_vec();
        b.extend_from_slice(b"1.0.00\0\0");
        let mut tag = |name: &str, kind: u32, value: u64| {
            let mut id = [0u8; 32];
            id[..name.len()].copy_from_slice(name.as_bytes());
            b.extend_from_slice(&id);
            b.extend_from_slice(&(-1i32).to_le_bytes());
            b.extend_from_slice(&kind.to_le_bytes());
            b.extend_from_slice(&value.to_le_bytes());
        };
        tag("TTResultFormat_TTTRRecType", 0x1000_0008, u64::from(code));
        tag(
            "TTResult_NumberOfRecords",
            0x1000_0008,
            records_claimed as u64,
        );
        tag("MeasDesc_GlobalResolution", 0x2000_0008, global_s.to_bits());
        tag("MeasDesc_Resolution", 0x2000_0008, res_s.to_bits());
        tag("Header_End", 0xFFFF_0008, 0);
        for r in records {
            b.extend_from_slice(&r.to_le_bytes());
        }
        b
    }

    /// PicoHarp T3: channel 4 bits, dtime 12, nsync 16; channel 15 dtime 0 is an overflow.
    fn pico(channel: u32, dtime: u32, nsync: u32) -> u32 {
        (channel << 28) | (dtime << 16) | nsync
    }

    /// HydraHarp v2 T3: special 1, channel 6, dtime 15, nsync 10.
    fn hydra(special: bool, channel: u32, dtime: u32, nsync: u32) -> u32 {
        (u32::from(special) << 31) | (channel << 25) | (dtime << 10) | nsync
    }

    fn mapping(channels: Option<Vec<u8>>, bin_ps: Option<f64>, speed: f64) -> ReplayMapping {
        ReplayMapping {
            channels,
            bin_ps,
            zero_code: 1023,
            speed,
            sync_channel: None,
        }
    }

    fn write(bytes: &[u8]) -> (tempfile::TempDir, PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("replay.ptu");
        std::fs::write(&path, bytes).unwrap();
        (dir, path)
    }

    /// Reads every frame until the camera says its data ended (or fails): the (pixel, code)
    /// counts, the frames, the footers' counters in order and the end.
    fn drain(camera: &mut PtuReplay) -> (Vec<u32>, u64, Vec<u32>, DeviceError) {
        let mut counts = vec![0u32; PIXELS * TDC_CODES];
        let mut batch = FrameBatch::with_capacity(32);
        let (mut frames, mut counters) = (0, Vec::new());
        loop {
            match camera.read_frames(&mut batch, 32, Duration::from_millis(100)) {
                Ok(_) => {
                    for f in batch.iter() {
                        frames += 1;
                        counters.push(f.footer.unwrap().frame_count);
                        for (p, &v) in f.pixels.iter().enumerate() {
                            if v != 0 {
                                counts[p * TDC_CODES + usize::from(v)] += 1;
                            }
                        }
                    }
                }
                Err(DeviceError::Timeout { .. }) => {}
                Err(e) => return (counts, frames, counters, e),
            }
        }
    }

    #[test]
    fn a_picoharp_t3_file_replays_to_exactly_its_records() {
        // 1 MHz sync (nsync in us), 4 ps dtime unit, 8 ps per code (2 dtime units).
        let mut records = Vec::new();
        let mut expected = vec![0u32; PIXELS * TDC_CODES];
        let mut wraps = 0u64;
        for k in 0..3000u32 {
            if k % 1000 == 0 && k > 0 {
                records.push(pico(15, 0, 0)); // overflow: nsync += 65 536
                wraps += 1;
            }
            let nsync = (k % 1000) * 60 + 1;
            if k == 1500 {
                records.push(pico(15, 4, nsync)); // marker 4: no photon
            }
            let channel = k % 4;
            let dtime = (k * 37) % 2000;
            records.push(pico(channel, dtime, nsync));
            // Pixel k of channels [3, 1, 0, 2] holds channel channels[k].
            let pixel = [2usize, 1, 3, 0][channel as usize];
            expected[pixel * TDC_CODES + (1023 - dtime as usize / 2)] += 1;
        }
        // Two photons on one pixel in one sync: the second opens a new frame, none is lost.
        records.push(pico(1, 10, 59_990));
        records.push(pico(1, 12, 59_990));
        expected[TDC_CODES + 1023 - 5] += 1;
        expected[TDC_CODES + 1023 - 6] += 1;
        // Unmapped channel 5, and a dtime past the codes (3000 / 2 >= 1023): dropped, counted.
        records.push(pico(5, 10, 59_995));
        records.push(pico(0, 3000, 59_999));
        let (_dir, path) = write(&ptu(0x0001_0303, records.len(), 1e-6, 4e-12, &records));
        let mut camera =
            PtuReplay::open(&path, &mapping(Some(vec![3, 1, 0, 2]), Some(8.0), 1e6)).unwrap();
        assert_eq!(camera.header().records, records.len() as u64);
        camera.set_mode(Mode::Timing).unwrap();
        camera.set_exposure(Duration::from_millis(5)).unwrap();
        camera.start().unwrap();
        let (counts, frames, counters, end) = drain(&mut camera);
        assert_eq!(counts, expected);
        assert_eq!(counts.iter().map(|&c| u64::from(c)).sum::<u64>(), 3002);
        assert_eq!((camera.unmapped(), camera.beyond_codes()), (1, 1));
        // File time spans 2 wraps of 65.536 ms and most of a third: at least that many 5 ms exposures, every
        // counter in order from 0 (no dropped frames).
        let span_ms = (wraps * 65_536 + 59_999) as f64 / 1e3;
        assert!(frames as f64 >= span_ms / 5.0, "{frames} frames");
        assert_eq!(counters, (0..frames as u32).collect::<Vec<_>>());
        assert!(
            matches!(&end, DeviceError::EndOfData { what } if what.contains(&format!("all {} records replayed", records.len()))),
            "{end}"
        );
        // A second start replays the whole file again.
        camera.start().unwrap();
        assert_eq!(drain(&mut camera).0, expected);
        assert!(camera.set_mode(Mode::Counting).is_err());
    }

    #[test]
    fn frames_are_paced_by_the_records_time_and_the_speed() {
        // HydraHarp v2 T3 at a 1 kHz sync: nsync in ms, one overflow record of 200 wraps
        // (204.8 s of file time) and photons up to 0.299 s past it, replayed at speed 1000.
        let records = [
            hydra(false, 0, 5, 10),
            hydra(true, 63, 0, 200),
            hydra(false, 1, 7, 100),
            hydra(false, 2, 9, 299),
        ];
        let (_dir, path) = write(&ptu(0x0101_0304, records.len(), 1e-3, 1e-12, &records));
        let mut camera = PtuReplay::open(&path, &mapping(None, None, 1000.0)).unwrap();
        camera.set_exposure(Duration::from_millis(50)).unwrap();
        let t = Instant::now();
        camera.start().unwrap();
        let (counts, frames, _, end) = drain(&mut camera);
        let wall = t.elapsed().as_secs_f64();
        // The last photon is at 204.8 + 0.299 s of file time: 0.205099 s at speed 1000.
        assert!((0.205_099..0.6).contains(&wall), "replayed in {wall} s");
        assert!(matches!(end, DeviceError::EndOfData { .. }), "{end}");
        // Frames of 50 ms of file time up to the one holding the last photon.
        assert_eq!(frames, 204_800 / 50 + 299 / 50 + 1);
        let at = |pixel: usize, dtime: usize| counts[pixel * TDC_CODES + 1023 - dtime];
        assert_eq!((at(0, 5), at(1, 7), at(2, 9)), (1, 1, 1));
    }

    #[test]
    fn picoharp_t2_photons_are_timed_from_the_last_sync() {
        // PicoHarp T2: channel 4 bits, time tag 28 (4 ps units here); channel 0 is the sync;
        // channel 15 with low bits 0 is an overflow of 210 698 240 units.
        let ph = |channel: u32, t: u32| (channel << 28) | t;
        let records = [
            ph(1, 50), // before the first sync: no nanotime
            ph(0, 1000),
            ph(1, 1040),
            ph(2, 1100),
            ph(0, 2_000_000),
            ph(1, 2_000_007),
            ph(15, 0),
            ph(0, 5),
            ph(3, 5 + 1023), // nanotime 1023: past code 1
            ph(3, 5 + 1022),
        ];
        let (_dir, path) = write(&ptu(0x0001_0203, records.len(), 4e-12, 4e-12, &records));
        let mut camera = PtuReplay::open(&path, &mapping(None, None, 1.0)).unwrap();
        camera.start().unwrap();
        let (counts, _, _, end) = drain(&mut camera);
        assert!(matches!(end, DeviceError::EndOfData { .. }), "{end}");
        let mut expected = vec![0u32; PIXELS * TDC_CODES];
        expected[TDC_CODES + 1023 - 40] += 1;
        expected[2 * TDC_CODES + 1023 - 100] += 1;
        expected[TDC_CODES + 1023 - 7] += 1;
        expected[3 * TDC_CODES + 1] += 1;
        assert_eq!(counts, expected);
        assert_eq!(
            (
                camera.before_first_sync(),
                camera.beyond_codes(),
                camera.unmapped()
            ),
            (1, 1, 0)
        );
        // T3 files time photons from the sync already: a sync channel is refused.
        let (_dir, t3) = write(&ptu(0x0001_0303, 0, 1e-6, 4e-12, &[]));
        let mut m = mapping(None, None, 1.0);
        m.sync_channel = Some(0);
        let e = PtuReplay::open(&t3, &m).unwrap_err().to_string();
        assert!(e.contains("sync_channel 0 is for T2 files"), "{e}");
    }

    #[test]
    fn damaged_files_name_the_file_and_the_byte_offset() {
        // An undefined special record (channel 20) after two photons: they are delivered, then
        // the reader's error.
        let records = [
            hydra(false, 0, 5, 1),
            hydra(false, 1, 6, 2),
            hydra(true, 20, 0, 3),
            hydra(false, 1, 6, 4),
        ];
        let bytes = ptu(0x0101_0304, records.len(), 1e-3, 1e-12, &records);
        let offset = bytes.len() - 8;
        let (_dir, path) = write(&bytes);
        let mut camera = PtuReplay::open(&path, &mapping(None, None, 1e6)).unwrap();
        camera.start().unwrap();
        let (counts, _, _, end) = drain(&mut camera);
        assert_eq!(counts.iter().sum::<u32>(), 2);
        let e = end.to_string();
        assert!(
            e.contains(&path.display().to_string())
                && e.contains(&format!("record 2 at byte offset {offset}"))
                && e.contains("special record with channel 20"),
            "{e}"
        );
        // More records claimed than the file holds: refused on open.
        let (_dir, path) = write(&ptu(0x0001_0303, 3, 1e-6, 4e-12, &[pico(0, 1, 1)]));
        let e = PtuReplay::open(&path, &mapping(None, None, 1.0))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(&path.display().to_string())
                && e.contains(
                    "claims 3 records (12 bytes) but only 4 bytes follow Header_End at byte offset"
                ),
            "{e}"
        );
        // An unknown record type in the header: refused on open, the tag's offset named.
        let (_dir, unknown) = write(&ptu(0x0001_0309, 0, 1e-6, 4e-12, &[]));
        let e = PtuReplay::open(&unknown, &mapping(None, None, 1.0))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(&unknown.display().to_string())
                && e.contains("TTResultFormat_TTTRRecType at byte offset 16 holds the unknown record type 0x00010309"),
            "{e}"
        );
        // A time unit no TCSPC file has (10 s per sync) is refused before any record is read.
        let (_dir, slow) = write(&ptu(0x0001_0303, 1, 10.0, 4e-12, &[pico(0, 1, 1)]));
        let e = PtuReplay::open(&slow, &mapping(None, None, 1.0))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("MeasDesc_GlobalResolution is 10 s, not a time unit in (0, 1] s"),
            "{e}"
        );
        // A file that shrinks after start: the record where it ends is named.
        let records: Vec<u32> = (0..5000).map(|k| pico(k % 4, 10, k)).collect();
        let bytes = ptu(0x0001_0303, records.len(), 1e-6, 4e-12, &records);
        let data = bytes.len() - 4 * records.len();
        let (_dir, path) = write(&bytes);
        // A bin that is not a whole number of the file's time unit.
        let e = PtuReplay::open(&path, &mapping(None, Some(6.0), 1.0))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("bin_ps 6 is not a whole multiple of the file's resolution"),
            "{e}"
        );
        let mut camera = PtuReplay::open(&path, &mapping(None, None, 1e6)).unwrap();
        camera.start().unwrap();
        std::fs::OpenOptions::new()
            .write(true)
            .open(&path)
            .unwrap()
            .set_len((data + 4 * 3000) as u64)
            .unwrap();
        let (counts, _, _, end) = drain(&mut camera);
        let e = end.to_string();
        assert!(
            e.contains(&format!(
                "truncated at byte offset {}: record 3000 of 5000 is missing",
                data + 4 * 3000
            )),
            "{e}"
        );
        assert_eq!(counts.iter().sum::<u32>(), 3000);
    }
}
