//! `allphotons bench localize`: one tag, and K selection up to 5, timed on the same synthetic
//! folders for allphotons and the SciPy reference (see [`crate::reference`]).

use std::path::{Path, PathBuf};
use std::time::Instant;

use allphotons_engine::acquire::cpu::thread_cpu_s;
use allphotons_engine::cases::{load_case, options_for, write_synth_tags, SynthTags, TagCase};
use allphotons_recon::localize::synth::Tag;
use allphotons_recon::localize::{localize, Localization, LocalizeOptions, Vec3};
use anyhow::Context;
use serde_json::json;

/// Options of `bench localize` (the flags of the same names).
#[derive(Debug, Clone, PartialEq)]
pub struct LocalizeBenchOptions {
    /// Work folder for the synthetic cases.
    pub out: PathBuf,
    /// Repetitions per figure (the median is reported).
    pub repeat: usize,
    /// Pixels per side of the benchmark images.
    pub pixels: usize,
    /// Python interpreter for the SciPy reference (env ALLPHOTONS_REF_PYTHON, else python3).
    pub reference_python: Option<String>,
    /// The SciPy reference script (default: `localize_scipy.py` in
    /// `$ALLPHOTONS_REFERENCE_DIR`; not shipped, so without either the reference is not run).
    pub reference_script: Option<PathBuf>,
    /// Run only this case.
    pub case: Option<String>,
    /// Print JSON.
    pub json: bool,
}

/// Median wall time and mean CPU time of `repeats` localizations of `case`, and the last result.
/// The thread's CPU time advances in scheduler ticks, so it is taken over all repetitions
/// together; on a shared machine it is the steadier of the two figures.
fn time_localize(
    case: &TagCase,
    opts: &LocalizeOptions,
    repeats: usize,
) -> anyhow::Result<(f64, Option<f64>, Localization)> {
    let mut times = Vec::new();
    let mut result = None;
    let c0 = thread_cpu_s();
    for _ in 0..repeats {
        let t = Instant::now();
        let r = localize(&case.wall, &case.image, opts)?;
        times.push(t.elapsed().as_secs_f64());
        result = Some(r);
    }
    let cpu = c0
        .zip(thread_cpu_s())
        .map(|(c0, c1)| (c1 - c0) / repeats as f64);
    times.sort_by(f64::total_cmp);
    Ok((times[times.len() / 2], cpu, result.context("no run")?))
}

/// RMS over the true tags of the distance to the nearest estimate.
fn rms_error(truth: &[Tag], est: &[Vec3]) -> f64 {
    if est.is_empty() {
        return f64::INFINITY;
    }
    let d2: f64 = truth
        .iter()
        .map(|t| {
            est.iter()
                .map(|e| (0..3).map(|a| (e[a] - t.position[a]).powi(2)).sum::<f64>())
                .fold(f64::INFINITY, f64::min)
        })
        .sum();
    (d2 / truth.len() as f64).sqrt()
}

fn run_reference(
    python: &str,
    script: Option<&Path>,
    case: &Path,
    kmax: usize,
) -> Result<(f64, Vec<Vec3>, usize), String> {
    let kmax = kmax.to_string();
    let v = crate::reference::run_json(
        python,
        script,
        [
            case.as_os_str(),
            "--method".as_ref(),
            "nls".as_ref(),
            "--noise".as_ref(),
            "poisson".as_ref(),
            "--bic".as_ref(),
            "poisson".as_ref(),
            "--kmax".as_ref(),
            kmax.as_ref(),
        ],
    )?;
    let time = v["nls"]["time_s"]
        .as_f64()
        .ok_or("reference JSON lacks nls.time_s")?;
    let tags: Vec<Vec3> = v["tags"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|t| {
            let p = t["position"].as_array()?;
            Some([
                p.first()?.as_f64()?,
                p.get(1)?.as_f64()?,
                p.get(2)?.as_f64()?,
            ])
        })
        .collect();
    let k = v["K"].as_u64().unwrap_or(0) as usize;
    Ok((time, tags, k))
}

/// Runs `bench localize`: one tag, and K selection up to 5, on the same folders for allphotons
/// and the SciPy reference.
pub fn bench(a: LocalizeBenchOptions) -> anyhow::Result<()> {
    let (report, lines) = measure_localize(&a)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        for l in lines {
            println!("{l}");
        }
    }
    Ok(())
}

/// Measures `bench localize`'s figures: the JSON report and the printed lines.
pub fn measure_localize(
    a: &LocalizeBenchOptions,
) -> anyhow::Result<(Vec<serde_json::Value>, Vec<String>)> {
    let mut lines = Vec::new();
    let python = crate::reference::python(a.reference_python.as_deref());
    let script = crate::reference::script(a.reference_script.as_deref(), "localize_scipy.py");
    // One tag with K fixed at 1; the same tag with K free (up to 5, the `localize` default:
    // early stopping ends the forward pass once K = 2 does not improve the criterion); three
    // tags with K up to 5.
    let cases = [
        ("one_tag", 1usize, 1usize, 1e6, "0.05,-0.03,0.3"),
        ("one_tag_k_free", 1, 5, 1e6, "0.05,-0.03,0.3"),
        (
            "k_up_to_5",
            3,
            5,
            1e7,
            "-0.15,0.1,0.25;0.12,0.12,0.35;0.05,-0.15,0.3",
        ),
    ];
    let mut report = Vec::new();
    for (name, _k, kmax, photons, positions) in cases
        .into_iter()
        .filter(|c| a.case.as_deref().is_none_or(|only| only == c.0))
    {
        let dir = a.out.join(name);
        let truth = write_synth_tags(&SynthTags {
            out: dir.clone(),
            tags: 1,
            positions: Some(positions.into()),
            photons,
            seed: 1,
            background: 0.01,
            clutter: false,
            clutter_albedo: 0.5,
            floor_y: -0.35,
            side_wall_x: None,
            pixels: a.pixels,
            wall_size: 0.6,
            grid: false,
        })?;
        let case = load_case(&dir)?;
        // The SciPy reference fits, selects K and gives Fisher uncertainties: timed against it
        // without the resolution figure, which is timed on its own after.
        let opts = LocalizeOptions {
            resolution: false,
            ..options_for(&case, kmax, 0)
        };
        let repeats = a.repeat.max(1);
        let (ours_t, ours_cpu, r) = time_localize(&case, &opts, repeats)?;
        let with_resolution = LocalizeOptions {
            resolution: true,
            ..opts.clone()
        };
        let (res_t, res_cpu, _) = time_localize(&case, &with_resolution, repeats)?;
        let cpu_text = ours_cpu.map_or(String::new(), |c| {
            format!(
                " ({:.2} ms CPU, mean; with the per-tag resolution figure {:.2} ms, {:.2} ms CPU)",
                c * 1e3,
                res_t * 1e3,
                res_cpu.unwrap_or(f64::NAN) * 1e3
            )
        });
        let ours_err = rms_error(
            &truth,
            &r.tags.iter().map(|t| t.position).collect::<Vec<_>>(),
        );
        let reference = run_reference(&python, script.as_deref(), &dir, kmax);
        let line = match &reference {
            Ok((rt, rtags, rk)) => {
                let rerr = rms_error(&truth, rtags);
                format!(
                    "{name}: {}x{} px, {photons:e} photons, K true {} / ours {} / SciPy {rk}: allphotons {:.2} ms{cpu_text}, RMS error {:.3e} m; SciPy {:.1} ms, RMS error {:.3e} m; time ratio SciPy/allphotons {:.1}x, error ratio allphotons/SciPy {:.2}",
                    a.pixels, a.pixels, truth.len(), r.k(), ours_t * 1e3, ours_err, rt * 1e3, rerr, rt / ours_t, ours_err / rerr
                )
            }
            Err(e) => format!(
                "{name}: {}x{} px, {photons:e} photons, K true {} / ours {}: allphotons {:.2} ms{cpu_text}, RMS error {:.3e} m; SciPy reference unavailable ({e})",
                a.pixels, a.pixels, truth.len(), r.k(), ours_t * 1e3, ours_err
            ),
        };
        report.push(json!({
            "case": name, "pixels": a.pixels, "photons": photons, "k_true": truth.len(), "k": r.k(),
            "time_s": ours_t, "cpu_s": ours_cpu, "rms_error_m": ours_err,
            "with_resolution_time_s": res_t, "with_resolution_cpu_s": res_cpu, "fits": r.fits, "iterations": r.iterations,
            "reference": match &reference {
                Ok((rt, rtags, rk)) => json!({"time_s": rt, "k": rk, "rms_error_m": rms_error(&truth, rtags)}),
                Err(e) => json!({"unavailable": e}),
            },
        }));
        lines.push(line);
    }
    Ok((report, lines))
}
