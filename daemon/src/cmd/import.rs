//! `allphotons import ptu FILE --out DIR`: a PicoQuant PTU file (T2 or T3 records) as a
//! measurement folder: one TCSPC histogram per detector channel, the time axis from the file,
//! the geometry from a `scene.toml` the user gives. `docs/ptu.md` says what is done to each
//! record type.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use allphotons_config::limits::MAX_ARRAY_ELEMENTS;
use allphotons_config::{parse_scatter_scene_with_timing, Illumination, Irf};
use allphotons_files::folder;
use allphotons_files::ptu::{Event, PtuReader, RecordType, TagValue};
use anyhow::Context;
use clap::{Args, Subcommand};
use ndarray::Array3;

/// What to import.
#[derive(Debug, Subcommand)]
pub enum ImportCommand {
    /// A PicoQuant PTU file (PicoHarp, HydraHarp, TimeHarp 260, MultiHarp; T2 or T3) as a
    /// measurement folder (histogram.npy + scene.toml).
    Ptu(PtuArgs),
}

/// Arguments of `import ptu`.
#[derive(Debug, Args)]
pub struct PtuArgs {
    /// The .ptu file.
    pub file: PathBuf,
    /// Output measurement folder.
    #[arg(long)]
    pub out: PathBuf,
    /// A scene.toml with the geometry the file cannot know: sensor.pixel_pitch_mm, [medium]
    /// (n, d1_mm, d2_mm), [illumination]; sensor.bin_width_ps and t0_ps come from the file.
    #[arg(long)]
    pub scene: Option<PathBuf>,
    /// Detector channels in pixel order (the records' channel fields, comma-separated);
    /// default: every channel that holds photons, ascending.
    #[arg(long, value_delimiter = ',')]
    pub channels: Option<Vec<u8>>,
    /// Histogram shape ROWSxCOLUMNS; the channels fill it row by row (default 1 x the number
    /// of channels).
    #[arg(long)]
    pub pixels: Option<String>,
    /// Bin width, ps: a whole multiple of the file's resolution (default: the resolution).
    #[arg(long)]
    pub bin_ps: Option<f64>,
    /// Number of time bins (default: T3 the sync period, within the dtime range; T2 the sync
    /// period from TTResult_SyncRate, else up to the latest photon after a sync, at most 65536).
    #[arg(long)]
    pub bins: Option<usize>,
    /// Leading edge of bin 0 relative to the pulse entering the slab, ps (the file's time
    /// origin is the sync; give the sync-to-slab delay as a negative t0).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub t0_ps: f64,
    /// T2 files: the channel whose records are the sync (default: PicoHarp T2 channel 0;
    /// HydraHarp-family T2 files mark syncs with their own special records).
    #[arg(long)]
    pub sync_channel: Option<u8>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Most bins when neither `--bins` nor the file fixes the window of a T2 histogram.
const MAX_DEFAULT_T2_BINS: usize = 1 << 16;

/// Most detector channels a record can name: the HydraHarp family's 6-bit channel field (the
/// PicoHarp's is 4 bits; `docs/ptu.md`).
const MAX_CHANNELS: usize = 64;

/// Most time bins per channel: every channel a file can hold, at this many bins, stays within
/// the array limit, so the per-channel counts never need a check of their own while streaming.
const MAX_BINS: usize = MAX_ARRAY_ELEMENTS / MAX_CHANNELS;

/// Runs `import`.
pub fn run(command: ImportCommand) -> anyhow::Result<()> {
    match command {
        ImportCommand::Ptu(args) => run_ptu(&args),
    }
}

fn run_ptu(a: &PtuArgs) -> anyhow::Result<()> {
    let Some(scene_path) = &a.scene else {
        anyhow::bail!(
            "import ptu needs --scene SCENE.toml: a PTU file holds the timing only; give a \
             scene.toml with sensor.pixel_pitch_mm, [medium] (n, d1_mm, d2_mm) and optionally \
             [illumination] and an IRF (sensor.bin_width_ps and sensor.t0_ps are set from the \
             file and --t0-ps)"
        );
    };
    let shape = a.pixels.as_deref().map(parse_pixels).transpose()?;
    if let Some(list) = &a.channels {
        if let Some((i, c)) = list
            .iter()
            .enumerate()
            .find(|(i, c)| list[..*i].contains(c))
        {
            anyhow::bail!(
                "--channels names channel {c} twice (entries {} and {}); each channel is one pixel",
                list.iter().position(|x| x == c).unwrap_or(0) + 1,
                i + 1
            );
        }
    }
    if a.out.exists() && std::fs::read_dir(&a.out).map_or(true, |mut d| d.next().is_some()) {
        anyhow::bail!(
            "--out {} already exists and is not empty; import writes a new measurement folder \
             (remove it or name another)",
            a.out.display()
        );
    }
    let mut reader = PtuReader::open(&a.file)?;
    let header = reader.header().clone();
    let t3 = header.record_type.is_t3();
    // The unit of the nanotime: the dtime unit (T3) or the time-tag unit (T2).
    let unit_s = if t3 {
        header.resolution_s
    } else {
        header.global_resolution_s
    };
    let unit_ps = unit_s * 1e12;
    let bin_ps = a.bin_ps.unwrap_or(unit_ps);
    let ratio = bin_ps / unit_ps;
    let per_bin = ratio.round();
    if !(ratio.is_finite() && per_bin >= 1.0 && (ratio - per_bin).abs() <= 1e-6 * per_bin) {
        anyhow::bail!(
            "--bin-ps {bin_ps} is not a whole multiple of the file's resolution {unit_ps} ps"
        );
    }
    let per_bin = per_bin as u64;
    let sync_rate = match header.tag("TTResult_SyncRate").map(|t| &t.value) {
        Some(TagValue::Int(r)) if *r > 0 => Some(*r as f64),
        _ => None,
    };
    let (bins, fixed) = match a.bins {
        Some(0) => anyhow::bail!("--bins must be at least 1"),
        Some(n) if n > MAX_BINS => anyhow::bail!("--bins {n} is above the limit of {MAX_BINS}"),
        Some(n) => (n, true),
        None if t3 => {
            let period = (header.global_resolution_s / (unit_s * per_bin as f64)).ceil();
            let range = u64::from(header.record_type.dtime_range()).div_ceil(per_bin);
            ((period as u64).clamp(1, range) as usize, true)
        }
        None => match sync_rate {
            Some(rate) => {
                let period = (1.0 / rate / (unit_s * per_bin as f64)).ceil();
                ((period as usize).clamp(1, MAX_BINS), true)
            }
            None => (MAX_DEFAULT_T2_BINS, false),
        },
    };
    // A shape the flags fix is checked before the file is read.
    if let (Some((rows, columns)), true) = (shape, fixed) {
        check_histogram_size(rows, columns, bins)?;
    }
    let sync_channel = match (a.sync_channel, header.record_type) {
        (Some(c), _) if t3 => {
            anyhow::bail!("--sync-channel {c}: T3 records time every photon from the sync already")
        }
        (Some(c), _) => Some(c),
        (None, RecordType::PicoHarpT2) => Some(0),
        (None, _) => None,
    };
    let t0_ps = a.t0_ps;
    let scene_text = std::fs::read_to_string(scene_path)
        .with_context(|| format!("cannot read the scene {}", scene_path.display()))?;
    let scene = parse_scatter_scene_with_timing(&scene_text, scene_path, bin_ps, t0_ps)
        .map_err(|e| anyhow::anyhow!("{e}"))?;

    // Stream the records: per channel, counts per output bin.
    let mut counts: BTreeMap<u8, Vec<u64>> = BTreeMap::new();
    let mut s = Summary::default();
    let mut last_sync: Option<u64> = None;
    for event in &mut reader {
        match event? {
            Event::Photon { channel, time, .. } if !t3 && Some(channel) == sync_channel => {
                s.syncs += 1;
                last_sync = Some(time);
            }
            Event::Sync { time } => {
                s.syncs += 1;
                last_sync = Some(time);
            }
            Event::Photon {
                channel,
                time,
                dtime,
            } => {
                s.photons += 1;
                *s.per_channel.entry(channel).or_insert(0) += 1;
                let nanotime = if t3 {
                    u64::from(dtime)
                } else {
                    match last_sync.map(|sync| time.checked_sub(sync)) {
                        Some(Some(since)) => since,
                        // Out of order (the hardware sorts photons and syncs, but a damaged
                        // file may not): no nanotime.
                        Some(None) => {
                            s.outside_window += 1;
                            continue;
                        }
                        None => {
                            s.before_first_sync += 1;
                            continue;
                        }
                    }
                };
                let bin = nanotime / per_bin;
                if bin >= bins as u64 {
                    s.outside_window += 1;
                    continue;
                }
                let bin = bin as usize;
                let row = counts.entry(channel).or_default();
                if row.len() <= bin {
                    row.resize(if fixed { bins } else { bin + 1 }, 0);
                }
                row[bin] += 1;
            }
            Event::Marker { .. } => s.markers += 1,
            Event::Overflow { wraps } => {
                s.overflows += 1;
                s.overflow_wraps += wraps;
            }
            _ => s.unknown_events += 1,
        }
    }
    let bins = if fixed {
        bins
    } else {
        counts.values().map(Vec::len).max().unwrap_or(1)
    };

    let channels: Vec<u8> = match &a.channels {
        Some(list) => list.clone(),
        None => s.per_channel.keys().copied().collect(),
    };
    if channels.is_empty() {
        anyhow::bail!(
            "{}: no photon records to histogram ({} records); nothing written",
            a.file.display(),
            header.records
        );
    }
    let (rows, columns) = shape.unwrap_or((1, channels.len()));
    check_histogram_size(rows, columns, bins)?;
    if rows * columns < channels.len() {
        anyhow::bail!(
            "--pixels {rows}x{columns} has {} pixels, fewer than the {} channels {channels:?}",
            rows * columns,
            channels.len()
        );
    }
    let mut histogram = Array3::<f64>::zeros((rows, columns, bins));
    let mut mapped = Vec::new();
    for (k, channel) in channels.iter().enumerate() {
        let (r, c) = (k / columns, k % columns);
        if let Some(row) = counts.get(channel) {
            for (t, &n) in row.iter().enumerate() {
                histogram[[r, c, t]] = n as f64;
            }
        }
        mapped.push(serde_json::json!({
            "channel": channel,
            "pixel": [r, c],
            "photons": s.per_channel.get(channel).copied().unwrap_or(0),
        }));
    }
    let histogrammed = histogram.sum() as u64;
    let unmapped: u64 = s
        .per_channel
        .iter()
        .filter(|(c, _)| !channels.contains(c))
        .map(|(_, n)| n)
        .sum();

    // Files the scene names beside itself travel with it.
    let scene_dir = scene_path.parent().unwrap_or(Path::new("."));
    let mut beside = Vec::new();
    if let Irf::File(f) = &scene.sensor.irf {
        beside.push(f.clone());
    }
    if let Illumination::Image { file } = &scene.illumination {
        beside.push(file.clone());
    }
    // Written beside the destination and renamed into place once it reads back, so a failure
    // leaves nothing at --out.
    let partial = partial_dir(&a.out);
    let written =
        write_folder(&partial, &scene, histogram.view(), scene_dir, &beside).and_then(|()| {
            std::fs::rename(&partial, &a.out).with_context(|| {
                format!("cannot move {} to {}", partial.display(), a.out.display())
            })
        });
    if let Err(e) = written {
        std::fs::remove_dir_all(&partial).ok();
        return Err(e);
    }

    let summary = serde_json::json!({
        "file": a.file.display().to_string(),
        "out": a.out.display().to_string(),
        "version": header.version,
        "record_type": header.record_type.name(),
        "record_type_code": format!("0x{:08x}", header.record_type.code()),
        "records": header.records,
        "photons": s.photons,
        "photons_histogrammed": histogrammed,
        "photons_outside_window": s.outside_window,
        "photons_before_first_sync": s.before_first_sync,
        "photons_on_unmapped_channels": unmapped,
        "syncs": s.syncs,
        "overflows": s.overflows,
        "overflow_wraps": s.overflow_wraps,
        "markers": s.markers,
        "other_events": s.unknown_events,
        "channels": mapped,
        "resolution_ps": unit_ps,
        "sync_period_ps": if t3 { Some(header.global_resolution_s * 1e12) } else { sync_rate.map(|r| 1e12 / r) },
        "bin_ps": bin_ps,
        "bins": bins,
        "t0_ps": t0_ps,
        "shape": [rows, columns, bins],
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "{}: {} records of {} (0x{:08x}), resolution {unit_ps} ps",
            a.file.display(),
            header.records,
            header.record_type.name(),
            header.record_type.code()
        );
        println!(
            "photons {} ({histogrammed} histogrammed, {} outside the window, {} before the first \
             sync, {unmapped} on unmapped channels), syncs {}, overflows {} ({} wraps), markers {}",
            s.photons,
            s.outside_window,
            s.before_first_sync,
            s.syncs,
            s.overflows,
            s.overflow_wraps,
            s.markers
        );
        let list: Vec<String> = channels
            .iter()
            .enumerate()
            .map(|(k, c)| format!("{c} -> [{}, {}]", k / columns, k % columns))
            .collect();
        println!(
            "channels {} -> histogram {rows} x {columns} x {bins} bins of {bin_ps} ps",
            list.join(", ")
        );
        println!("wrote {}", a.out.display());
    }
    Ok(())
}

#[derive(Debug, Default)]
struct Summary {
    photons: u64,
    per_channel: BTreeMap<u8, u64>,
    outside_window: u64,
    before_first_sync: u64,
    syncs: u64,
    overflows: u64,
    overflow_wraps: u64,
    markers: u64,
    unknown_events: u64,
}

/// A `rows x columns x bins` histogram within the array limit.
fn check_histogram_size(rows: usize, columns: usize, bins: usize) -> anyhow::Result<()> {
    if rows.saturating_mul(columns).saturating_mul(bins) > MAX_ARRAY_ELEMENTS {
        anyhow::bail!(
            "a {rows} x {columns} x {bins} histogram is above the array limit of \
             {MAX_ARRAY_ELEMENTS} cells (fewer --pixels or --bins, or a wider --bin-ps)"
        );
    }
    Ok(())
}

/// The folder an import is written into before it is renamed to `out`.
fn partial_dir(out: &Path) -> PathBuf {
    let name = out
        .file_name()
        .map_or_else(|| "import".into(), |n| n.to_string_lossy().into_owned());
    out.with_file_name(format!(".{name}.partial-{}", std::process::id()))
}

/// Writes the measurement folder at `dir` (histogram, scene, the files the scene names
/// beside itself) and reads it back as every other command reads it.
fn write_folder(
    dir: &Path,
    scene: &allphotons_config::ScatterScene,
    histogram: ndarray::ArrayView3<'_, f64>,
    scene_dir: &Path,
    beside: &[PathBuf],
) -> anyhow::Result<()> {
    if dir.exists() {
        std::fs::remove_dir_all(dir)
            .with_context(|| format!("cannot remove the stale {}", dir.display()))?;
    }
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    folder::write_measurement(dir, scene, histogram, &[])?;
    for f in beside {
        let (from, to) = (scene_dir.join(f), dir.join(f));
        if let Some(parent) = to.parent() {
            std::fs::create_dir_all(parent)
                .with_context(|| format!("cannot create {}", parent.display()))?;
        }
        std::fs::copy(&from, &to).with_context(|| {
            format!(
                "the scene names {}; cannot copy it into the measurement folder",
                from.display()
            )
        })?;
    }
    folder::load_measurement(dir)?;
    Ok(())
}

/// `ROWSxCOLUMNS` (or `ROWS,COLUMNS`).
fn parse_pixels(text: &str) -> anyhow::Result<(usize, usize)> {
    let parts: Vec<&str> = text.split(['x', 'X', ',']).collect();
    let parsed = match parts.as_slice() {
        [r, c] => r.trim().parse::<usize>().ok().zip(c.trim().parse().ok()),
        _ => None,
    };
    match parsed {
        Some((r, c)) if r >= 1 && c >= 1 => Ok((r, c)),
        _ => anyhow::bail!("--pixels {text:?}: expected ROWSxCOLUMNS, e.g. 2x2"),
    }
}
