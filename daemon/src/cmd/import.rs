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
    #[arg(long, required_unless_present = "store")]
    pub out: Option<PathBuf>,
    /// Also (or instead of --out) import the file into this run store as a photon-mode run:
    /// every photon on a listed channel as a detection (frame = the sync count of T3 records,
    /// the time tag of T2 records), the histogram as increments, so `runs export ID` (npy,
    /// nexus, photon-hdf5) reads it like an acquisition.
    #[arg(long)]
    pub store: Option<PathBuf>,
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
    if let Some(out) = &a.out {
        if out.exists() && std::fs::read_dir(out).map_or(true, |mut d| d.next().is_some()) {
            anyhow::bail!(
                "--out {} already exists and is not empty; import writes a new measurement \
                 folder (remove it or name another)",
                out.display()
            );
        }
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
    let sync_rate_hz = header.sync_rate_hz();
    // The run first (it may be refused for reasons the folder is not), then the folder.
    let run = match &a.store {
        Some(store) => {
            if !beside.is_empty() {
                anyhow::bail!(
                    "--store: the scene {} names {} beside it, which a run cannot carry (its \
                     manifest keeps the scene's text only); import to --out, or give a scene \
                     without files and export the run with `runs export ID --scene`",
                    scene_path.display(),
                    beside
                        .iter()
                        .map(|f| f.display().to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                );
            }
            let plan = RunPlan {
                store,
                t3,
                per_bin,
                bins,
                rows,
                columns,
                channels: &channels,
                sync_channel,
                scene: &scene,
                unit_s,
                bin_ps,
                t0_ps,
                sync_rate_hz,
                frame_s: header.global_resolution_s,
                dtime_range: header.record_type.dtime_range(),
            };
            let run = import_run(a, &header, &plan)?;
            // The run's histogram is the folder's, count for count.
            if run.histogram_photons != histogrammed {
                anyhow::bail!(
                    "{}: the run {} holds {} photons in its histogram, the import {histogrammed}",
                    a.file.display(),
                    run.run_id,
                    run.histogram_photons
                );
            }
            Some(run)
        }
        None => None,
    };
    if let Some(out) = &a.out {
        // Written beside the destination and renamed into place once it reads back, so a
        // failure leaves nothing at --out.
        let partial = partial_dir(out);
        let written = write_folder(&partial, &scene, histogram.view(), scene_dir, &beside)
            .and_then(|()| {
                std::fs::rename(&partial, out).with_context(|| {
                    format!("cannot move {} to {}", partial.display(), out.display())
                })
            });
        if let Err(e) = written {
            std::fs::remove_dir_all(&partial).ok();
            return Err(e);
        }
    }

    let summary = serde_json::json!({
        "file": a.file.display().to_string(),
        "out": a.out.as_ref().map(|o| o.display().to_string()),
        "run_id": run.as_ref().map(|r| r.run_id.clone()),
        "run_detections": run.as_ref().map(|r| r.detections),
        "photons_without_a_code": run.as_ref().map(|r| r.without_code),
        "laser_repetition_rate_hz": sync_rate_hz,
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
        if let Some(out) = &a.out {
            println!("wrote {}", out.display());
        }
        if let Some(r) = &run {
            println!(
                "run {} in {}: {} detections, {} histogram increments{}",
                r.run_id,
                a.store.as_deref().unwrap_or(Path::new(".")).display(),
                r.detections,
                r.increments,
                if r.without_code > 0 {
                    format!(
                        " ({} photons past the last TDC code, not kept as detections)",
                        r.without_code
                    )
                } else {
                    String::new()
                }
            );
        }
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

/// What the run import needs to know from the first pass.
struct RunPlan<'a> {
    store: &'a Path,
    t3: bool,
    /// File units (dtime or time-tag units) per bin.
    per_bin: u64,
    bins: usize,
    rows: usize,
    columns: usize,
    channels: &'a [u8],
    sync_channel: Option<u8>,
    scene: &'a allphotons_config::ScatterScene,
    /// The nanotime unit, s.
    unit_s: f64,
    bin_ps: f64,
    t0_ps: f64,
    /// The laser's repetition rate (the sync rate) when the file gives it.
    sync_rate_hz: Option<f64>,
    /// The time of one frame (the unit of `time`): the sync period (T3) or the time-tag unit
    /// (T2), s.
    frame_s: f64,
    /// T3: the dtime field's range in file units; T2: 0.
    dtime_range: u32,
}

/// What the run import wrote.
struct ImportedRun {
    run_id: String,
    detections: u64,
    increments: u64,
    histogram_photons: u64,
    /// Photons on listed channels whose nanotime is past the last TDC code (T2 files only: a
    /// T3 file's dtime range always fits), counted, not kept.
    without_code: u64,
}

/// Photons per record pair (a photon batch and its histogram increment).
const RUN_BATCH_PHOTONS: usize = 1 << 18;

/// The second pass: the file's records as a photon-mode run in `plan.store`. A photon's
/// frame is its record's time (T3: the sync count; T2: the time tag), its TDC code
/// `zero_code - bin` (codes count down as the camera's do; `zero_code` covers the dtime range
/// of a T3 file and 65 535 bins of a T2 file), its pixel its channel's place in
/// `plan.channels`. Each batch of photons is one photon record and one histogram increment of
/// the photons inside the window, so the run's histogram is the import's, bin for bin.
fn import_run(
    a: &PtuArgs,
    header: &allphotons_files::ptu::PtuHeader,
    plan: &RunPlan<'_>,
) -> anyhow::Result<ImportedRun> {
    use allphotons_runstore::record::{Counts, HistogramIncrement, PhotonBatch, Record};
    use allphotons_runstore::{RunSpec, RunState, RunStore, WriterSettings};

    const MAX_CODE: u64 = (1 << 16) - 1;
    let bins = plan.bins as u64;
    if bins > MAX_CODE {
        anyhow::bail!(
            "--store: a photon-mode run gives each photon a 16-bit TDC code, so at most \
             {MAX_CODE} bins; this import has {bins} (a smaller --bins or a wider --bin-ps)"
        );
    }
    let zero_code = if plan.t3 {
        bins.max(u64::from(plan.dtime_range).div_ceil(plan.per_bin))
            .min(MAX_CODE)
    } else {
        MAX_CODE
    };
    // The histogram's shape is the folder's.
    let (rows, cols) = (plan.rows, plan.columns);
    let name = a.file.file_name().map_or_else(
        || a.file.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    let parameters = serde_json::json!({
        "source": "import ptu",
        "mode": "tcspc",
        "photon_mode": true,
        "file": a.file.display().to_string(),
        "record_type": header.record_type.name(),
        "exposure_s": plan.frame_s,
        "frame": if plan.t3 { "one sync period (the records' nsync count)" } else { "one time-tag unit (MeasDesc_GlobalResolution)" },
        "laser_repetition_rate_hz": plan.sync_rate_hz,
        "time_window": {"zero_code": zero_code, "bins": bins},
        "bin_ps": plan.bin_ps,
        "resolution_ps": plan.unit_s * 1e12,
        "t0_ps": plan.t0_ps,
        "channels": plan.channels,
        "sync_channel": plan.sync_channel,
    });
    let mut provenance = allphotons_files::provenance::Provenance::capture();
    provenance.add_input(&a.file)?;
    if let Some(scene) = &a.scene {
        provenance.add_input(scene)?;
    }
    let spec = RunSpec {
        config: serde_json::json!({"rig": format!("PTU file {name} (import ptu)")}),
        devices: [(
            "camera".to_owned(),
            format!("{} (PTU file {name})", header.record_type.name()),
        )]
        .into_iter()
        .collect(),
        parameters,
        scene_toml: Some(plan.scene.to_toml_string()),
        provenance: Some(provenance.to_json()),
    };
    let store = RunStore::new(plan.store);
    let mut writer = store.create(spec.clone(), WriterSettings::default())?;
    let run_id = writer.run_id().to_owned();
    let dir = store.root().join(&run_id);
    let shape = [rows, cols, plan.bins];
    let mut docs = allphotons_engine::acquire::documents::AcquisitionDocuments::open(
        &dir,
        &run_id,
        "import ptu",
        &spec,
        shape,
        false,
        None,
        std::time::Duration::from_secs(1),
    );
    let mut pixel_of = [None::<u16>; 256];
    for (k, &c) in plan.channels.iter().enumerate() {
        pixel_of[usize::from(c)] = Some(k as u16);
    }
    let mut out = ImportedRun {
        run_id: run_id.clone(),
        detections: 0,
        increments: 0,
        histogram_photons: 0,
        without_code: 0,
    };
    let empty_batch = |first_frame: u64| PhotonBatch {
        first_frame,
        frames: 0,
        rows: rows as u32,
        cols: cols as u32,
        codes: (zero_code + 1) as u32,
        frame: Vec::new(),
        pixel: Vec::new(),
        code: Vec::new(),
        flags: Vec::new(),
    };
    let mut batch = empty_batch(0);
    let mut sparse: Vec<(u32, u32)> = Vec::new();
    let mut last_time = 0u64;
    let mut last_sync: Option<u64> = None;
    // Appends the batch (ending at frame `end`) and its increment.
    let mut flush = |batch: &mut PhotonBatch,
                     sparse: &mut Vec<(u32, u32)>,
                     end: u64,
                     out: &mut ImportedRun,
                     writer: &mut allphotons_runstore::RunWriter|
     -> anyhow::Result<()> {
        let frames = end.saturating_sub(batch.first_frame);
        if frames == 0 && batch.pixel.is_empty() {
            return Ok(());
        }
        batch.frames = frames;
        let inc = HistogramIncrement {
            first_frame: batch.first_frame,
            frames,
            rows: rows as u32,
            cols: cols as u32,
            bins: plan.bins as u32,
            counts: Counts::Sparse(std::mem::take(sparse)),
        };
        out.histogram_photons += inc.photons();
        out.detections += batch.pixel.len() as u64;
        out.increments += 1;
        let next = empty_batch(end);
        let full = std::mem::replace(batch, next);
        if !full.pixel.is_empty() {
            writer.append_waiting(Record::Photons(full))?;
        }
        writer.append_waiting(Record::Histogram(inc.clone()))?;
        if let Some(d) = docs.as_mut() {
            d.increment(&inc);
        }
        Ok(())
    };
    let mut reader = PtuReader::open(&a.file)?;
    let mut failure = None;
    for event in &mut reader {
        let event = match event {
            Ok(e) => e,
            Err(e) => {
                failure = Some(anyhow::Error::from(e));
                break;
            }
        };
        let (channel, time, dtime) = match event {
            Event::Photon { channel, time, .. }
                if !plan.t3 && Some(channel) == plan.sync_channel =>
            {
                last_sync = Some(time);
                last_time = last_time.max(time);
                continue;
            }
            Event::Sync { time } => {
                last_sync = Some(time);
                last_time = last_time.max(time);
                continue;
            }
            Event::Marker { time, .. } => {
                last_time = last_time.max(time);
                continue;
            }
            Event::Photon {
                channel,
                time,
                dtime,
            } => (channel, time, dtime),
            _ => continue,
        };
        last_time = last_time.max(time);
        let Some(pixel) = pixel_of[usize::from(channel)] else {
            continue;
        };
        let nanotime = if plan.t3 {
            u64::from(dtime)
        } else {
            match last_sync.and_then(|sync| time.checked_sub(sync)) {
                Some(since) => since,
                None => continue,
            }
        };
        let bin = nanotime / plan.per_bin;
        if bin >= zero_code {
            out.without_code += 1;
            continue;
        }
        let offset = time.saturating_sub(batch.first_frame);
        if batch.pixel.len() >= RUN_BATCH_PHOTONS || offset > u64::from(u32::MAX) {
            if let Err(e) = flush(&mut batch, &mut sparse, time, &mut out, &mut writer) {
                failure = Some(e);
                break;
            }
        }
        let offset = time.saturating_sub(batch.first_frame);
        batch.frame.push(offset as u32);
        batch.pixel.push(pixel);
        batch.code.push((zero_code - bin) as u16);
        batch.flags.push(0);
        if bin < bins {
            sparse.push(((u64::from(pixel) * bins + bin) as u32, 1));
        }
    }
    if failure.is_none() {
        if let Err(e) = flush(
            &mut batch,
            &mut sparse,
            last_time + 1,
            &mut out,
            &mut writer,
        ) {
            failure = Some(e);
        }
    }
    let (state, reason) = match &failure {
        None => (RunState::Finished, None),
        Some(e) => (RunState::Failed, Some(format!("{e:#}"))),
    };
    writer.set_stopped_by(Some("end_of_data".to_owned()));
    let finished = writer.finish(state, reason.clone());
    if let Some(d) = docs {
        d.stop(
            finished.as_ref().map_or(RunState::Failed, |m| m.state),
            reason.as_deref(),
        );
    }
    let manifest = finished?;
    if let Some(e) = failure {
        return Err(e.context(format!("importing into run {run_id} (left as failed)")));
    }
    if manifest.state != RunState::Finished {
        anyhow::bail!(
            "run {run_id} ended {}: {}",
            manifest.state.as_str(),
            manifest.reason.unwrap_or_default()
        );
    }
    Ok(out)
}
