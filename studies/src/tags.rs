//! `allphotons bench tags`: speed against accuracy for hidden-tag localization (issue 8, item 3).
//!
//! Every scene is the synthetic relay wall of `synth tags` (32 x 32 pixels over 0.6 m, normal
//! +z), tags of intensity z^2 (about the same peak irradiance at any depth), a constant
//! background of 1 % of the mean tag signal, Poisson counts at the stated photon budget. Five
//! parts, each a CSV and a PNG, with one markdown summary `tags.md`:
//! - `pareto`: parametric (LM, K <= 1 and K <= 3) vs OMP and NNLS on voxel grids of pitch
//!   10 / 6 / 4 / 2 cm laterally (1.5x that in depth): error against time;
//! - `photons`: one-tag error against photons beside sqrt(CRB) (`recon::localize::crb`);
//! - `spacing`: two equal tags at 0.3 m depth, separation 2-45 cm: error and the fraction of
//!   draws that resolve both (K = 2 and each within half the separation), beside the computed
//!   resolution figure (`recon::localize::merge`) of the merged pair;
//! - `order`: K selection for 1-5 tags, with every K's BIC;
//! - `clutter`: a floor's second bounce at albedo 0-0.8, fitted without and with the floor term.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use allphotons_recon::localize::crb::cramer_rao;
use allphotons_recon::localize::merge::unresolved_within;
use allphotons_recon::localize::omp::{nnls_localize, omp_localize, VoxelDictionary, VoxelGrid};
use allphotons_recon::localize::synth::{render, scale_to_photons, FloorClutter, Scene, Tag};
use allphotons_recon::localize::{
    localize, Background, FloorPlane, HiddenVolume, LocalizeOptions, NoiseModel, Vec3, Wall,
};
use anyhow::Context;
use rand::{Rng, SeedableRng};

use allphotons_files::chart::{Axis, Chart, Marker, Series};

use crate::table::{Cell, Row, StudyTable};

const BLUE: [u8; 3] = [30, 70, 200];
const RED: [u8; 3] = [210, 40, 40];
const GREEN: [u8; 3] = [20, 150, 60];
const GREY: [u8; 3] = [110, 110, 110];

/// Options of `bench tags` (the flags of the same names).
#[derive(Debug, Clone, PartialEq)]
pub struct TagsOptions {
    /// Output folder (docs/bench in the repository).
    pub out: PathBuf,
    /// Poisson draws per point (the photons part uses 4x as many).
    pub draws: usize,
    /// Parts to run (default all): pareto, photons, spacing, order, clutter.
    pub only: Vec<String>,
    /// The small, fast subset the CI regression test runs: fewer methods, budgets, spacings
    /// and scenes (a few seconds).
    pub ci: bool,
}

fn wall() -> anyhow::Result<Wall> {
    let (n, size) = (32usize, 0.6);
    let pitch = size / n as f64;
    let o = [-0.5 * size + 0.5 * pitch, -0.5 * size + 0.5 * pitch, 0.0];
    Ok(Wall::planar(
        n,
        n,
        o,
        [pitch, 0.0, 0.0],
        [0.0, pitch, 0.0],
        [0.0, 0.0, 1.0],
    )?)
}

fn volume() -> HiddenVolume {
    HiddenVolume {
        min: [-0.4, -0.4, 0.01],
        max: [0.4, 0.4, 1.0],
    }
}

/// The voxel methods' volume: where the tags are placed, so the grids stay small.
fn voxel_volume() -> HiddenVolume {
    HiddenVolume {
        min: [-0.3, -0.3, 0.05],
        max: [0.3, 0.3, 0.65],
    }
}

/// A scene at a photon budget: the mean image and the true tags and background (image units).
struct Case {
    mean: Vec<f64>,
    tags: Vec<Tag>,
    background: f64,
}

fn case(
    wall: &Wall,
    positions: &[Vec3],
    photons: f64,
    clutter: Option<FloorClutter>,
) -> anyhow::Result<Case> {
    let tags: Vec<Tag> = positions
        .iter()
        .map(|p| Tag {
            position: *p,
            intensity: p[2] * p[2],
        })
        .collect();
    let signal = render(
        wall,
        &Scene {
            tags: tags.clone(),
            background: Background::None,
            background_coefficients: vec![],
            clutter,
            reflectors: Vec::new(),
            subpixel: 4,
        },
    )?;
    let bg = 0.01 * signal.iter().sum::<f64>() / signal.len() as f64;
    let mut mean: Vec<f64> = signal.iter().map(|s| s + bg).collect();
    let scale = scale_to_photons(&mut mean, photons)?;
    Ok(Case {
        mean,
        tags: tags
            .iter()
            .map(|t| Tag {
                position: t.position,
                intensity: t.intensity * scale,
            })
            .collect(),
        background: bg * scale,
    })
}

fn draw(mean: &[f64], rng: &mut rand::rngs::StdRng) -> Vec<f64> {
    mean.iter()
        .map(|&m| allphotons_recon::stats::poisson(m, rng))
        .collect()
}

/// Squared distances from each true tag to its nearest estimate.
fn nearest_d2(truth: &[Tag], est: &[Vec3]) -> Vec<f64> {
    truth
        .iter()
        .map(|t| {
            est.iter()
                .map(|e| (0..3).map(|a| (e[a] - t.position[a]).powi(2)).sum::<f64>())
                .fold(f64::INFINITY, f64::min)
        })
        .collect()
}

fn rms(d2: &[f64]) -> f64 {
    if d2.is_empty() {
        return f64::NAN;
    }
    (d2.iter().sum::<f64>() / d2.len() as f64).sqrt()
}

/// A localizer under test.
#[derive(Clone)]
enum Method {
    Parametric { max_tags: usize, floor: bool },
    Omp { lateral_m: f64, max: usize },
    Nnls { lateral_m: f64, max: usize },
}

impl Method {
    fn name(&self) -> String {
        match self {
            Method::Parametric { max_tags, floor } => format!(
                "parametric K<={max_tags}{}",
                if *floor { " +floor" } else { "" }
            ),
            Method::Omp { lateral_m, .. } => format!("OMP {:.0} cm", lateral_m * 100.0),
            Method::Nnls { lateral_m, .. } => format!("NNLS {:.0} cm", lateral_m * 100.0),
        }
    }
}

/// A method bound to a wall (the voxel dictionary is built once, its time kept apart).
struct Bound {
    method: Method,
    dict: Option<VoxelDictionary>,
    build_s: f64,
    options: LocalizeOptions,
}

fn bind(wall: &Wall, m: &Method, floor: Option<FloorPlane>) -> anyhow::Result<Bound> {
    let mut options = LocalizeOptions::new(volume());
    let (mut dict, mut build_s) = (None, 0.0);
    match m {
        Method::Parametric { max_tags, floor: f } => {
            options.max_tags = *max_tags;
            if *f {
                options.floor = floor;
            }
        }
        Method::Omp { lateral_m, .. } | Method::Nnls { lateral_m, .. } => {
            let t = Instant::now();
            let grid = VoxelGrid {
                volume: voxel_volume(),
                pitch: [*lateral_m, *lateral_m, 1.5 * lateral_m],
            };
            dict = Some(VoxelDictionary::new(wall, &grid, Background::Constant, 1)?);
            build_s = t.elapsed().as_secs_f64();
        }
    }
    Ok(Bound {
        method: m.clone(),
        dict,
        build_s,
        options,
    })
}

/// One localization: estimates, chosen K, BIC per K, seconds, and (parametric) the brightest
/// tag's resolution figure as `result.json` reports it.
struct Found {
    positions: Vec<Vec3>,
    k: usize,
    criteria: Vec<(usize, f64)>,
    seconds: f64,
    unresolved: Option<f64>,
}

fn run(b: &Bound, wall: &Wall, image: &[f64], seed: u64) -> anyhow::Result<Found> {
    let t = Instant::now();
    let found = match (&b.method, &b.dict) {
        (Method::Parametric { .. }, _) => {
            let mut o = b.options.clone();
            o.seed = seed;
            let r = localize(wall, image, &o)?;
            Found {
                positions: r.tags.iter().map(|t| t.position).collect(),
                k: r.k(),
                criteria: r.best_per_k().iter().map(|c| (c.k, c.criterion)).collect(),
                seconds: 0.0,
                unresolved: r.tags.first().and_then(|t| t.unresolved_within),
            }
        }
        (Method::Omp { max, .. }, Some(d)) | (Method::Nnls { max, .. }, Some(d)) => {
            let r = if matches!(b.method, Method::Omp { .. }) {
                omp_localize(d, image, *max, NoiseModel::Poisson)?
            } else {
                nnls_localize(d, image, *max, NoiseModel::Poisson)?
            };
            Found {
                positions: r.tags.iter().map(|t| t.position).collect(),
                k: r.tags.len(),
                criteria: r.criteria.clone(),
                seconds: 0.0,
                unresolved: None,
            }
        }
        _ => anyhow::bail!("a voxel method without its dictionary"),
    };
    Ok(Found {
        seconds: t.elapsed().as_secs_f64(),
        ..found
    })
}

fn write(path: &Path, text: &str) -> anyhow::Result<()> {
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// A number cell written with `text`.
fn num(value: f64, text: String) -> Cell {
    Cell::num(value, text)
}

/// The rows of `t` whose method name starts with `prefix`, as (x, y) of two columns, y kept
/// above `floor` (a zero error still shows on a log axis).
fn by_method(t: &StudyTable, prefix: &str, x: &str, y: &str, floor: f64) -> Vec<(f64, f64)> {
    t.series(x, y, |r| r.text("method").starts_with(prefix))
        .into_iter()
        .map(|(a, b)| (a, b.max(floor)))
        .collect()
}

/// The points sorted by x (for a line).
fn sorted(mut v: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    v.sort_by(|a, b| a.0.total_cmp(&b.0));
    v
}

/// The count behind a fraction of `draws` (the CSV keeps the fraction).
fn count(r: &Row<'_>, column: &str, draws: usize) -> usize {
    (r.value(column) * draws as f64).round() as usize
}

/// The chart of a tags part: 800 x 440 pixels, y the 3-D RMS error in metres on a log axis
/// unless given.
fn tags_chart(x: Axis, y: Axis) -> Chart {
    Chart::new(x, y, 800, 440)
}

/// The columns of `tags_order.csv`.
const ORDER_COLUMNS: [(&str, &str); 11] = [
    ("k_true", ""),
    ("draw", ""),
    ("method", ""),
    ("k_chosen", ""),
    ("rms_error_m", "m"),
    ("time_s", "s"),
    ("bic_k1", ""),
    ("bic_k2", ""),
    ("bic_k3", ""),
    ("bic_k4", ""),
    ("bic_k5", ""),
];

const GREY_LINE: [u8; 3] = [120, 120, 120];

/// The sqrt(CRB) of the one-tag scene of the Pareto part (3-D, metres): a property of the
/// scene, not of the draws, so the chart can be drawn again from the CSV.
pub(crate) fn one_tag_crb() -> anyhow::Result<f64> {
    let wall = wall()?;
    let c = case(&wall, &[ONE_TAG], 1e6, None)?;
    Ok(cramer_rao(&wall, &c.tags, Background::Constant, &[c.background], 2)?.rms_3d[0])
}

/// `tags_pareto.png`: error against time per method family, beside sqrt(CRB).
pub(crate) fn pareto_chart(t: &StudyTable, crb: f64, out: &Path) -> anyhow::Result<()> {
    let pts = |prefix| {
        by_method(t, prefix, "time_s", "rms_error_m", 1e-5)
            .into_iter()
            .map(|(x, y)| (x.max(1e-5), y))
            .collect()
    };
    let crb_line = sorted(
        t.rows()
            .map(|r| (r.value("time_s").max(1e-5), crb))
            .collect(),
    );
    tags_chart(
        Axis::log("time per localization (s)"),
        Axis::log("3-D RMS error (m)"),
    )
    .with(Series::points(
        "parametric",
        pts("parametric"),
        BLUE,
        Marker::FilledCircle,
    ))
    .with(Series::points(
        "OMP (pitch 10/6/4/2 cm)",
        pts("OMP"),
        RED,
        Marker::Cross,
    ))
    .with(Series::points(
        "NNLS (pitch 10/6/4/2 cm)",
        pts("NNLS"),
        GREEN,
        Marker::OpenSquare,
    ))
    .with(Series {
        marker: None,
        ..Series::line("sqrt(CRB)", crb_line, GREY_LINE, Marker::Plus)
    })
    .write(&out.join("tags_pareto.png"))?;
    Ok(())
}

/// `tags_photons.png`: error against photons beside sqrt(CRB) and twice it.
pub(crate) fn photons_chart(t: &StudyTable, out: &Path) -> anyhow::Result<()> {
    let crb = sorted(by_method(t, "parametric", "photons", "sqrt_crb_m", 0.0));
    let two = crb.iter().map(|(x, y)| (*x, 2.0 * y)).collect();
    tags_chart(
        Axis::log("photons (counts)"),
        Axis::log("3-D RMS error (m)"),
    )
    .with(Series::points(
        "parametric",
        by_method(t, "parametric", "photons", "rms_error_m", 1e-6),
        BLUE,
        Marker::FilledCircle,
    ))
    .with(Series::points(
        "OMP 4 cm",
        by_method(t, "OMP", "photons", "rms_error_m", 1e-6),
        RED,
        Marker::Cross,
    ))
    .with(Series::line("sqrt(CRB)", crb, GREY_LINE, Marker::Plus))
    .with(Series::line("2 sqrt(CRB)", two, GREY, Marker::OpenDiamond))
    .write(&out.join("tags_photons.png"))?;
    Ok(())
}

/// `tags_spacing.png`: two tags' error against their separation.
pub(crate) fn spacing_chart(t: &StudyTable, out: &Path) -> anyhow::Result<()> {
    let pts = |prefix| by_method(t, prefix, "separation_m", "rms_error_m", 1e-5);
    let crb = sorted(
        by_method(t, "parametric", "separation_m", "sqrt_crb_m", 0.0)
            .into_iter()
            .filter(|p| p.1.is_finite())
            .collect(),
    );
    tags_chart(Axis::log("separation (m)"), Axis::log("3-D RMS error (m)"))
        .with(Series::points(
            "parametric K<=3",
            pts("parametric"),
            BLUE,
            Marker::FilledCircle,
        ))
        .with(Series::points("OMP 4 cm", pts("OMP"), RED, Marker::Cross))
        .with(Series::points(
            "NNLS 4 cm",
            pts("NNLS"),
            GREEN,
            Marker::OpenSquare,
        ))
        .with(Series::line(
            "sqrt(CRB), two tags",
            crb,
            GREY_LINE,
            Marker::Plus,
        ))
        .write(&out.join("tags_spacing.png"))?;
    Ok(())
}

/// Per (true K, method), in the CSV's order: the scenes with K chosen right and the K chosen
/// in each scene.
fn order_summary(t: &StudyTable) -> Vec<(usize, String, usize, Vec<usize>)> {
    let mut v: Vec<(usize, String, usize, Vec<usize>)> = Vec::new();
    for r in t.rows() {
        let (k, chosen) = (r.value("k_true") as usize, r.value("k_chosen") as usize);
        let method = r.text("method");
        let at = match v.iter().position(|e| e.0 == k && e.1 == method) {
            Some(i) => i,
            None => {
                v.push((k, method.to_owned(), 0, Vec::new()));
                v.len() - 1
            }
        };
        v[at].2 += usize::from(chosen == k);
        v[at].3.push(chosen);
    }
    v
}

/// `tags_order.png`: the fraction of scenes with K chosen right against the true K. The
/// voxel methods often coincide; their markers (cross inside open square) show both.
pub(crate) fn order_chart(t: &StudyTable, out: &Path) -> anyhow::Result<()> {
    let summary = order_summary(t);
    let pts = |prefix: &str| -> Vec<(f64, f64)> {
        summary
            .iter()
            .filter(|s| s.1.starts_with(prefix))
            .map(|s| (s.0 as f64, s.2 as f64 / s.3.len() as f64))
            .collect()
    };
    let mut c = tags_chart(
        Axis::count("true number of tags (count)"),
        Axis::linear("scenes with K chosen right (fraction)"),
    )
    .with(Series::points(
        "parametric + BIC",
        pts("parametric"),
        BLUE,
        Marker::FilledCircle,
    ))
    .with(Series::points(
        "OMP 4 cm + BIC",
        pts("OMP"),
        RED,
        Marker::Cross,
    ));
    if summary.iter().any(|s| s.1.starts_with("NNLS")) {
        c = c.with(Series::points(
            "NNLS 4 cm + BIC",
            pts("NNLS"),
            GREEN,
            Marker::OpenSquare,
        ));
    }
    c.write(&out.join("tags_order.png"))?;
    Ok(())
}

/// `tags_clutter.png`: error against the floor's albedo, fitted without and with the floor.
pub(crate) fn clutter_chart(t: &StudyTable, out: &Path) -> anyhow::Result<()> {
    let without = |r: &Row<'_>| !r.text("method").ends_with("+floor");
    let crb = sorted(t.series("albedo", "sqrt_crb_m", without));
    let err = |floor: bool| {
        t.series("albedo", "rms_error_m", |r| without(r) != floor)
            .into_iter()
            .map(|(x, y)| (x, y.max(1e-5)))
            .collect()
    };
    tags_chart(
        Axis::linear("floor albedo (fraction)"),
        Axis::log("3-D RMS error (m)"),
    )
    .with(Series::points(
        "without floor term",
        err(false),
        RED,
        Marker::Cross,
    ))
    .with(Series::points(
        "with floor term",
        err(true),
        BLUE,
        Marker::OpenCircle,
    ))
    .with(Series::line(
        "sqrt(CRB), no clutter model",
        crb,
        GREY_LINE,
        Marker::Plus,
    ))
    .write(&out.join("tags_clutter.png"))?;
    Ok(())
}

fn mm(v: f64) -> String {
    if v.is_finite() {
        format!("{:.2}", v * 1e3)
    } else {
        "-".into()
    }
}

fn keep(a: &TagsOptions, part: &str) -> bool {
    a.only.is_empty() || a.only.iter().any(|o| o == part)
}

const ONE_TAG: Vec3 = [0.05, -0.03, 0.3];

/// The whole study; returns the markdown summary.
pub fn tags(a: TagsOptions) -> anyhow::Result<()> {
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let wall = wall()?;
    let draws = a.draws.max(1);
    let t0 = Instant::now();
    let mut md =
        String::from("# Speed against accuracy, hidden tags (`allphotons bench tags`)\n\n");
    let _ = writeln!(
        md,
        "Scenes: relay wall of 32 x 32 pixels over 0.6 m (normal +z), tags of intensity z^2, a constant background of 1 % of the mean tag signal, Poisson counts; \
         {draws} draws per point unless stated. Errors are 3-D RMS distances from each true tag to its nearest estimate, in mm. \
         Times are wall times on a shared 2-core machine (indicative, +-30 %); voxel methods' times exclude building the dictionary (reported apart, built once per rig).\n"
    );
    if keep(&a, "pareto") {
        pareto(&a, &wall, draws, &mut md)?;
    }
    if keep(&a, "photons") {
        photons(&a, &wall, 4 * draws, &mut md)?;
    }
    if keep(&a, "spacing") {
        spacing(&a, &wall, draws, &mut md)?;
    }
    if keep(&a, "order") {
        order(&a, &wall, draws, &mut md)?;
    }
    if keep(&a, "clutter") {
        clutter(&a, &wall, draws, &mut md)?;
    }
    let _ = writeln!(md, "\nThe study took {:.0} s.", t0.elapsed().as_secs_f64());
    write(&a.out.join("tags.md"), &md)?;
    println!(
        "wrote {} (tags.md and tags_*.csv / tags_*.png) in {:.0} s",
        a.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

fn pareto(a: &TagsOptions, wall: &Wall, draws: usize, md: &mut String) -> anyhow::Result<()> {
    let mut methods = vec![
        Method::Parametric {
            max_tags: 1,
            floor: false,
        },
        Method::Parametric {
            max_tags: 3,
            floor: false,
        },
    ];
    let pitches: &[f64] = if a.ci {
        &[0.06]
    } else {
        &[0.10, 0.06, 0.04, 0.02]
    };
    if a.ci {
        methods.truncate(1);
    }
    for &p in pitches {
        methods.push(Method::Omp {
            lateral_m: p,
            max: 3,
        });
        methods.push(Method::Nnls {
            lateral_m: p,
            max: 3,
        });
    }
    let c = case(wall, &[ONE_TAG], 1e6, None)?;
    let crb = cramer_rao(wall, &c.tags, Background::Constant, &[c.background], 2)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let images: Vec<Vec<f64>> = (0..draws).map(|_| draw(&c.mean, &mut rng)).collect();
    let mut t = StudyTable::new(&[
        ("method", ""),
        ("build_s", "s"),
        ("time_s", "s"),
        ("rms_error_m", "m"),
        ("k_correct_fraction", ""),
    ]);
    for m in &methods {
        let b = bind(wall, m, None)?;
        let (mut d2, mut times, mut kok) = (Vec::new(), Vec::new(), 0);
        for (i, img) in images.iter().enumerate() {
            let f = run(&b, wall, img, i as u64)?;
            d2.extend(nearest_d2(&c.tags, &f.positions));
            times.push(f.seconds);
            kok += usize::from(f.k == 1);
        }
        times.sort_by(f64::total_cmp);
        let time = times[times.len() / 2];
        let e = rms(&d2);
        eprintln!(
            "tags pareto {:<22} {:>8.4} s  RMS {} mm",
            m.name(),
            time,
            mm(e)
        );
        let fraction = kok as f64 / draws as f64;
        t.push(vec![
            Cell::text(m.name()),
            num(b.build_s, format!("{:.4}", b.build_s)),
            num(time, format!("{time:.5}")),
            num(e, format!("{e:.6e}")),
            num(fraction, format!("{fraction:.2}")),
        ]);
    }
    t.write_csv(&a.out.join("tags_pareto.csv"))?;
    pareto_chart(&t, crb.rms_3d[0], &a.out)?;
    let _ = writeln!(
        md,
        "## Error against time (`tags_pareto.csv`, `tags_pareto.png`)\n\nOne tag at ({}, {}, {}) m, 1e6 photons; sqrt(CRB) = {} mm (3-D). The voxel methods choose up to 3 atoms/tags by BIC.\n\n![tags: error against time](tags_pareto.png)\n",
        ONE_TAG[0], ONE_TAG[1], ONE_TAG[2], mm(crb.rms_3d[0])
    );
    md.push_str(&t.markdown(
        &[
            ("method", &|r| r.text("method").to_owned()),
            ("dictionary s", &|r| format!("{:.3}", r.value("build_s"))),
            ("time s", &|r| format!("{:.4}", r.value("time_s"))),
            ("RMS error mm", &|r| mm(r.value("rms_error_m"))),
            ("K = 1", &|r| {
                format!("{}/{draws}", count(r, "k_correct_fraction", draws))
            }),
        ],
        |_| true,
    ));
    md.push('\n');
    Ok(())
}

fn photons(a: &TagsOptions, wall: &Wall, draws: usize, md: &mut String) -> anyhow::Result<()> {
    let budgets: &[f64] = if a.ci {
        &[1e6]
    } else {
        &[1e3, 3e3, 1e4, 1e5, 1e6, 1e7]
    };
    let methods = [
        Method::Parametric {
            max_tags: 1,
            floor: false,
        },
        Method::Omp {
            lateral_m: 0.04,
            max: 3,
        },
    ];
    let bound: Vec<Bound> = methods
        .iter()
        .map(|m| bind(wall, m, None))
        .collect::<anyhow::Result<_>>()?;
    let mut t = StudyTable::new(&[
        ("photons", "counts"),
        ("method", ""),
        ("rms_error_m", "m"),
        ("sqrt_crb_m", "m"),
        ("ratio_to_crb", ""),
        ("k_correct_fraction", ""),
    ]);
    let mut rng = rand::rngs::StdRng::seed_from_u64(12);
    for &p in budgets {
        let c = case(wall, &[ONE_TAG], p, None)?;
        let crb = cramer_rao(wall, &c.tags, Background::Constant, &[c.background], 2)?.rms_3d[0];
        let images: Vec<Vec<f64>> = (0..draws).map(|_| draw(&c.mean, &mut rng)).collect();
        for b in &bound {
            let (mut d2, mut kok) = (Vec::new(), 0);
            for (i, img) in images.iter().enumerate() {
                let f = run(b, wall, img, i as u64)?;
                d2.extend(nearest_d2(&c.tags, &f.positions));
                kok += usize::from(f.k == 1);
            }
            let e = rms(&d2);
            eprintln!(
                "tags photons {p:>8.0e} {:<16} RMS {} mm, sqrt(CRB) {} mm",
                b.method.name(),
                mm(e),
                mm(crb)
            );
            let (ratio, fraction) = (e / crb, kok as f64 / draws as f64);
            t.push(vec![
                num(p, format!("{p:e}")),
                Cell::text(b.method.name()),
                num(e, format!("{e:.6e}")),
                num(crb, format!("{crb:.6e}")),
                num(ratio, format!("{ratio:.3}")),
                num(fraction, format!("{fraction:.2}")),
            ]);
        }
    }
    t.write_csv(&a.out.join("tags_photons.csv"))?;
    photons_chart(&t, &a.out)?;
    let _ = writeln!(
        md,
        "## Error against photons (`tags_photons.csv`, `tags_photons.png`)\n\nOne tag at ({}, {}, {}) m, {draws} draws per budget.\n\n![tags: error against photons](tags_photons.png)\n",
        ONE_TAG[0], ONE_TAG[1], ONE_TAG[2]
    );
    md.push_str(&t.markdown(
        &[
            ("photons", &|r| format!("{:.0e}", r.value("photons"))),
            ("method", &|r| r.text("method").to_owned()),
            ("RMS error mm", &|r| mm(r.value("rms_error_m"))),
            ("sqrt(CRB) mm", &|r| mm(r.value("sqrt_crb_m"))),
            ("ratio", &|r| {
                format!("{:.2}", r.value("rms_error_m") / r.value("sqrt_crb_m"))
            }),
            ("K = 1", &|r| {
                format!("{}/{draws}", count(r, "k_correct_fraction", draws))
            }),
        ],
        |_| true,
    ));
    md.push('\n');
    Ok(())
}

/// The resolution figure (`recon::localize::merge`) of what a fit sees of a pair too close to
/// separate: one tag of the pair's light at its centroid, with the scene's background at the
/// photon budget; along `direction`, or (`None`) along the direction the data constrain least,
/// as `result.json` reports it.
fn merged_figure(
    wall: &Wall,
    centre: Vec3,
    photons: f64,
    direction: Option<Vec3>,
) -> anyhow::Result<Option<f64>> {
    let c = case(wall, &[centre, centre], photons, None)?;
    let merged = Tag {
        position: centre,
        intensity: c.tags.iter().map(|t| t.intensity).sum(),
    };
    Ok(unresolved_within(
        wall,
        &[merged],
        Background::Constant,
        &[c.background],
        &LocalizeOptions::new(volume()),
        direction,
    )?[0])
}

/// The parametric draws at one separation of the spacing study.
struct SpacingCounts {
    separation: f64,
    /// With K = 1.
    one: usize,
    /// With K = 2.
    two: usize,
    /// Resolved (K = 2, each tag within half the separation).
    resolved: usize,
}

fn spacing(a: &TagsOptions, wall: &Wall, draws: usize, md: &mut String) -> anyhow::Result<()> {
    let seps: &[f64] = if a.ci {
        &[0.2]
    } else {
        &[0.02, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.45]
    };
    let methods = [
        Method::Parametric {
            max_tags: 3,
            floor: false,
        },
        Method::Omp {
            lateral_m: 0.04,
            max: 3,
        },
        Method::Nnls {
            lateral_m: 0.04,
            max: 3,
        },
    ];
    let bound: Vec<Bound> = methods
        .iter()
        .map(|m| bind(wall, m, None))
        .collect::<anyhow::Result<_>>()?;
    let photons = 1e6;
    let centre = [0.0, 0.0, 0.3];
    // The computed figure along the separation axis, and along the weakest direction.
    let figure_x = merged_figure(wall, centre, photons, Some([1.0, 0.0, 0.0]))?;
    let figure_weakest = merged_figure(wall, centre, photons, None)?;
    let mut t = StudyTable::new(&[
        ("separation_m", "m"),
        ("method", ""),
        ("rms_error_m", "m"),
        ("sqrt_crb_m", "m"),
        ("resolved_fraction", ""),
        ("k_mean", ""),
        ("unresolved_within_x_m", "m"),
        ("reported_unresolved_within_m", "m"),
    ]);
    // Per separation, the parametric draws with K = 1, with K = 2 and resolved.
    let mut k_counts: Vec<SpacingCounts> = Vec::new();
    let mut rng = rand::rngs::StdRng::seed_from_u64(13);
    for &s in seps {
        let pos = [[-0.5 * s, 0.0, 0.3], [0.5 * s, 0.0, 0.3]];
        let c = case(wall, &pos, photons, None)?;
        let crb = cramer_rao(wall, &c.tags, Background::Constant, &[c.background], 2)
            .map(|r| rms(&r.rms_3d.iter().map(|v| v * v).collect::<Vec<_>>()))
            .unwrap_or(f64::INFINITY);
        let images: Vec<Vec<f64>> = (0..draws).map(|_| draw(&c.mean, &mut rng)).collect();
        for b in &bound {
            let (mut d2, mut resolved, mut ks) = (Vec::new(), 0, 0);
            let (mut k1, mut k2, mut reported) = (0, 0, Vec::new());
            for (i, img) in images.iter().enumerate() {
                let f = run(b, wall, img, i as u64)?;
                let near = nearest_d2(&c.tags, &f.positions);
                // Both found, each by its own estimate, within half the separation.
                let distinct = f.positions.len() >= 2 && {
                    let nearest = |t: &Tag| {
                        (0..f.positions.len())
                            .min_by(|&x, &y| {
                                let d = |e: &Vec3| {
                                    (0..3)
                                        .map(|ax| (e[ax] - t.position[ax]).powi(2))
                                        .sum::<f64>()
                                };
                                d(&f.positions[x]).total_cmp(&d(&f.positions[y]))
                            })
                            .unwrap_or(0)
                    };
                    nearest(&c.tags[0]) != nearest(&c.tags[1])
                };
                if f.k == 2 && distinct && near.iter().all(|d| d.sqrt() < 0.5 * s) {
                    resolved += 1;
                }
                ks += f.k;
                k1 += usize::from(f.k == 1);
                k2 += usize::from(f.k == 2);
                reported.extend(f.unresolved);
                d2.extend(near);
            }
            let e = rms(&d2);
            reported.sort_by(f64::total_cmp);
            let reported = reported.get(reported.len() / 2).copied();
            eprintln!(
                "tags spacing {s:.3} m {:<16} RMS {} mm, resolved {resolved}/{draws}",
                b.method.name(),
                mm(e)
            );
            let (fraction, k_mean) = (resolved as f64 / draws as f64, ks as f64 / draws as f64);
            let metres = |v: Option<f64>| v.map_or(Cell::empty(), |v| num(v, format!("{v:.6e}")));
            t.push(vec![
                num(s, format!("{s}")),
                Cell::text(b.method.name()),
                num(e, format!("{e:.6e}")),
                num(crb, format!("{crb:.6e}")),
                num(fraction, format!("{fraction:.2}")),
                num(k_mean, format!("{k_mean:.2}")),
                metres(figure_x),
                metres(reported),
            ]);
            if matches!(b.method, Method::Parametric { .. }) {
                k_counts.push(SpacingCounts {
                    separation: s,
                    one: k1,
                    two: k2,
                    resolved,
                });
            }
        }
    }
    t.write_csv(&a.out.join("tags_spacing.csv"))?;
    spacing_chart(&t, &a.out)?;
    let _ = writeln!(
        md,
        "## Two tags against their spacing (`tags_spacing.csv`, `tags_spacing.png`)\n\nTwo equal tags at 0.3 m depth, separated along x, {photons:e} photons. Resolved = K = 2 and each true tag has its own estimate within half the separation. `unresolved_within_x_m` is the computed figure below; `reported_unresolved_within_m` the median over draws of the brightest tag's `unresolved_within_m` in `result.json` (along the direction the data constrain least).\n\n![tags: error against spacing](tags_spacing.png)\n"
    );
    md.push_str(&t.markdown(
        &[
            ("separation cm", &|r| {
                format!("{:.1}", r.value("separation_m") * 100.0)
            }),
            ("method", &|r| r.text("method").to_owned()),
            ("RMS error mm", &|r| mm(r.value("rms_error_m"))),
            ("sqrt(CRB) mm", &|r| mm(r.value("sqrt_crb_m"))),
            ("resolved", &|r| {
                format!("{}/{draws}", count(r, "resolved_fraction", draws))
            }),
            ("mean K", &|r| format!("{:.1}", r.value("k_mean"))),
        ],
        |_| true,
    ));
    let cm =
        |v: Option<f64>, none: &str| v.map_or(none.to_owned(), |v| format!("{:.1} cm", v * 100.0));
    let faint = "no figure (too faint to say)";
    let never = "no separation tried";
    // Measured: the widest separation with K = 1 in every draw, and the narrowest from which on
    // every draw has K = 2 (and is resolved).
    let all_one = k_counts
        .iter()
        .filter(|c| c.one == draws)
        .map(|c| c.separation)
        .fold(None, |m: Option<f64>, s| Some(m.map_or(s, |m| m.max(s))));
    let from = |ok: &dyn Fn(&SpacingCounts) -> bool| {
        let mut first = None;
        for c in k_counts.iter().rev() {
            if !ok(c) {
                break;
            }
            first = Some(c.separation);
        }
        first
    };
    let all_two = from(&|c| c.two == draws);
    let all_resolved = from(&|c| c.resolved == draws);
    let _ = writeln!(
        md,
        "\nResolution figure (`recon::localize::merge`: where the expected deviance of splitting one tag of the pair's light at its centroid into two equal halves reaches the BIC penalty of the extra tag, at this photon budget and background): a second tag is not expected to be separated closer than **{}** along x (the separation axis), **{}** along the line of sight (the direction the data constrain least, the `unresolved_within_m` of `result.json`). Measured (parametric, separations as in the table): the widest separation with one tag in every draw {}; two tags in every draw from {} on; resolved in every draw from {} on.",
        cm(figure_x, faint),
        cm(figure_weakest, faint),
        cm(all_one, never),
        cm(all_two, never),
        cm(all_resolved, never),
    );
    md.push('\n');
    Ok(())
}

fn placements(k: usize, rng: &mut rand::rngs::StdRng) -> Vec<Vec3> {
    let mut v: Vec<Vec3> = Vec::new();
    while v.len() < k {
        let p = [
            rng.gen_range(-0.2..0.2),
            rng.gen_range(-0.2..0.2),
            rng.gen_range(0.15..0.5),
        ];
        if v.iter()
            .all(|q| (0..3).map(|a| (p[a] - q[a]).powi(2)).sum::<f64>().sqrt() >= 0.15)
        {
            v.push(p);
        }
    }
    v
}

fn order(a: &TagsOptions, wall: &Wall, draws: usize, md: &mut String) -> anyhow::Result<()> {
    let kmax = if a.ci { 3 } else { 5 };
    let methods = [
        Method::Parametric {
            max_tags: kmax,
            floor: false,
        },
        Method::Omp {
            lateral_m: 0.04,
            max: kmax,
        },
        Method::Nnls {
            lateral_m: 0.04,
            max: kmax,
        },
    ];
    // The CI subset leaves out the slow NNLS and runs two scenes per K.
    let methods: Vec<Method> = methods
        .into_iter()
        .filter(|m| !(a.ci && matches!(m, Method::Nnls { .. })))
        .collect();
    let draws = if a.ci { draws.min(2) } else { draws };
    let bound: Vec<Bound> = methods
        .iter()
        .map(|m| bind(wall, m, None))
        .collect::<anyhow::Result<_>>()?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(14);
    let mut t = StudyTable::new(&ORDER_COLUMNS);
    let mut example = Vec::new();
    for k in 1..=kmax {
        let mut correct = vec![0usize; bound.len()];
        let mut chosen = vec![Vec::new(); bound.len()];
        for d in 0..draws {
            let c = case(wall, &placements(k, &mut rng), 1e7, None)?;
            let img = draw(&c.mean, &mut rng);
            for (j, b) in bound.iter().enumerate() {
                let f = run(b, wall, &img, d as u64)?;
                let e = rms(&nearest_d2(&c.tags, &f.positions));
                correct[j] += usize::from(f.k == k);
                chosen[j].push(f.k);
                let mut cells = vec![
                    Cell::text(k.to_string()),
                    Cell::text(d.to_string()),
                    Cell::text(b.method.name()),
                    Cell::text(f.k.to_string()),
                    num(e, format!("{e:.6e}")),
                    num(f.seconds, format!("{:.4}", f.seconds)),
                ];
                cells.extend((1..=5).map(|kk| {
                    f.criteria
                        .iter()
                        .find(|c| c.0 == kk)
                        .map_or(Cell::empty(), |c| num(c.1, format!("{:.1}", c.1)))
                }));
                t.push(cells);
                if d == 0 && j == 0 {
                    example.push((k, f.criteria.clone()));
                }
            }
        }
        for (j, b) in bound.iter().enumerate() {
            eprintln!(
                "tags order K={k} {:<16} correct {}/{draws} chose {:?}",
                b.method.name(),
                correct[j],
                chosen[j]
            );
        }
    }
    t.write_csv(&a.out.join("tags_order.csv"))?;
    order_chart(&t, &a.out)?;
    let _ = writeln!(
        md,
        "## K selection for 1-5 tags (`tags_order.csv`, `tags_order.png`)\n\nTags placed at random (|x|, |y| < 0.2 m, depth 0.15-0.5 m, at least 0.15 m apart), 1e7 photons, {draws} scenes per K, K chosen by BIC from 1 to {kmax}.\n\n![tags: K selection](tags_order.png)\n\n| true K | method | right | chosen K per scene |\n|---|---|---|---|"
    );
    for (k, n, c, ch) in order_summary(&t) {
        let _ = writeln!(md, "| {k} | {n} | {c}/{draws} | {ch:?} |");
    }
    md.push_str("\nBIC (Poisson deviance + p ln N, smaller is better) of the parametric fit per K, first scene of each true K:\n\n| true K | K=1 | K=2 | K=3 | K=4 | K=5 |\n|---|---|---|---|---|---|\n");
    for (k, crit) in &example {
        let cells: Vec<String> = (1..=5)
            .map(|kk| {
                crit.iter()
                    .find(|c| c.0 == kk)
                    .map_or("-".into(), |c| format!("{:.1}", c.1))
            })
            .collect();
        let _ = writeln!(md, "| {k} | {} |", cells.join(" | "));
    }
    md.push('\n');
    Ok(())
}

fn clutter(a: &TagsOptions, wall: &Wall, draws: usize, md: &mut String) -> anyhow::Result<()> {
    let albedos: &[f64] = if a.ci { &[0.5] } else { &[0.0, 0.25, 0.5, 0.8] };
    let floor = |albedo| FloorClutter {
        centre: [0.0, -0.35, 0.5],
        normal: [0.0, 1.0, 0.0],
        half_size: 0.5,
        albedo,
        patches: 32,
    };
    let plane = FloorPlane {
        centre: [0.0, -0.35, 0.5],
        normal: [0.0, 1.0, 0.0],
        half_size: 0.5,
        patches: 32,
    };
    let methods = [
        Method::Parametric {
            max_tags: 3,
            floor: false,
        },
        Method::Parametric {
            max_tags: 3,
            floor: true,
        },
    ];
    let bound: Vec<Bound> = methods
        .iter()
        .map(|m| bind(wall, m, Some(plane)))
        .collect::<anyhow::Result<_>>()?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(15);
    let mut t = StudyTable::new(&[
        ("albedo", ""),
        ("method", ""),
        ("rms_error_m", "m"),
        ("sqrt_crb_m", "m"),
        ("k_correct_fraction", ""),
        ("time_s", "s"),
    ]);
    for &al in albedos {
        let c = case(wall, &[ONE_TAG], 1e6, (al > 0.0).then(|| floor(al)))?;
        let crb = cramer_rao(wall, &c.tags, Background::Constant, &[c.background], 2)?.rms_3d[0];
        let images: Vec<Vec<f64>> = (0..draws).map(|_| draw(&c.mean, &mut rng)).collect();
        for b in &bound {
            let (mut d2, mut kok, mut times) = (Vec::new(), 0, Vec::new());
            for (i, img) in images.iter().enumerate() {
                let f = run(b, wall, img, i as u64)?;
                d2.extend(nearest_d2(&c.tags, &f.positions));
                kok += usize::from(f.k == 1);
                times.push(f.seconds);
            }
            times.sort_by(f64::total_cmp);
            let (e, time) = (rms(&d2), times[times.len() / 2]);
            eprintln!(
                "tags clutter {al:.2} {:<24} RMS {} mm, K=1 {kok}/{draws}",
                b.method.name(),
                mm(e)
            );
            let fraction = kok as f64 / draws as f64;
            t.push(vec![
                num(al, format!("{al}")),
                Cell::text(b.method.name()),
                num(e, format!("{e:.6e}")),
                num(crb, format!("{crb:.6e}")),
                num(fraction, format!("{fraction:.2}")),
                num(time, format!("{time:.4}")),
            ]);
        }
    }
    t.write_csv(&a.out.join("tags_clutter.csv"))?;
    clutter_chart(&t, &a.out)?;
    let _ = writeln!(
        md,
        "## Clutter: a floor's second bounce (`tags_clutter.csv`, `tags_clutter.png`)\n\nOne tag at ({}, {}, {}) m, 1e6 photons, a floor plane y = -0.35 m (1 m square, 32 x 32 patches) lighting the wall by a second bounce; fitted with K <= 3 without and with the floor term (known geometry, albedo fitted).\n\n![tags: clutter](tags_clutter.png)\n",
        ONE_TAG[0], ONE_TAG[1], ONE_TAG[2]
    );
    md.push_str(&t.markdown(
        &[
            ("floor albedo", &|r| format!("{:.2}", r.value("albedo"))),
            ("method", &|r| r.text("method").to_owned()),
            ("RMS error mm", &|r| mm(r.value("rms_error_m"))),
            ("sqrt(CRB) mm", &|r| mm(r.value("sqrt_crb_m"))),
            ("K = 1", &|r| {
                format!("{}/{draws}", count(r, "k_correct_fraction", draws))
            }),
            ("time s", &|r| format!("{:.3}", r.value("time_s"))),
        ],
        |_| true,
    ));
    md.push('\n');
    Ok(())
}
