//! `allphotons localize <folder> --out <dir>`: hidden tags from a relay-wall image
//! (docs/design.md 4.2 and 5), and the flags of `synth tags`; the tag folders themselves are
//! read and written by `allphotons_engine::cases`.
//!
//! Reads `image.npy` (rows x columns) and `scene.toml` (`[wall]` points file or planar grid),
//! runs the parametric method (Poisson maximum likelihood, K and background by BIC) or the OMP
//! baseline, and writes `result.json` and `localize.png` (image | model | residual).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::{Args, ValueEnum};
use ndarray::Array2;

use allphotons_engine::cases::{
    load_case, localize_case_beside, LocalizeMethod, Localized, SynthTags, TagCase,
};
use allphotons_files::chart::{self, Panel};

/// Which method localizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Method {
    /// Continuous Poisson maximum likelihood (Levenberg-Marquardt), K by BIC.
    Parametric,
    /// Voxel dictionary with orthogonal matching pursuit (the linear baseline).
    Omp,
    /// Voxel dictionary with non-negative least squares, neighbouring voxels merged into tags
    /// and their number chosen by BIC (a second linear baseline).
    Nnls,
}

/// Arguments of `localize`.
#[derive(Debug, Clone, Args)]
pub struct LocalizeArgs {
    /// Folder with image.npy and scene.toml.
    pub folder: PathBuf,
    /// Output folder for result.json and localize.png.
    #[arg(long)]
    pub out: PathBuf,
    /// Method.
    #[arg(long, value_enum, default_value_t = Method::Parametric)]
    pub method: Method,
    /// Largest number of tags tried.
    #[arg(long, default_value_t = 5)]
    pub max_tags: usize,
    /// Seed of the random starts.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print result.json to stdout.
    #[arg(long)]
    pub json: bool,
}

/// The human line's account of a tag's resolution figure and issues (parametric results only).
fn unresolved_text(t: &serde_json::Value) -> String {
    let mut out = String::new();
    if t.get("unresolved_within_m").is_some() {
        match t["unresolved_within_m"].as_f64() {
            Some(d) => {
                let along: Vec<String> = t["unresolved_direction"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    // Rounded first, so that -0.00004 prints as 0.00.
                    .map(|v| {
                        let r = (v.as_f64().unwrap_or(f64::NAN) * 100.0).round() / 100.0;
                        format!("{:.2}", r + 0.0)
                    })
                    .collect();
                let _ = write!(
                    out,
                    "; a second tag closer than {d:.3} m (along [{}]) would not be resolved",
                    along.join(", ")
                );
            }
            None => out.push_str("; too faint to say how close a second tag could hide"),
        }
    }
    if let Some(issues) = t["issues"].as_array().filter(|i| !i.is_empty()) {
        let names: Vec<&str> = issues.iter().filter_map(|i| i.as_str()).collect();
        let _ = write!(out, " [{}]", names.join(", "));
    }
    out
}

fn write_png(out: &Path, case: &TagCase, model: &[f64]) -> anyhow::Result<()> {
    let (r, c) = (case.wall.rows(), case.wall.cols());
    let img = Array2::from_shape_vec((r, c), case.image.clone())?;
    let m = Array2::from_shape_vec((r, c), model.to_vec())?;
    let res = &img - &m;
    let scale = (256 / r.max(c)).clamp(1, 8) as u32;
    let panel = |title, image| Panel {
        title,
        image,
        unit: "counts per pixel",
    };
    chart::write_panels(
        &out.join("localize.png"),
        &[
            panel("image", img.view()),
            panel("model", m.view()),
            panel("residual (image - model)", res.view()),
        ],
        scale,
    )?;
    Ok(())
}

/// Runs `localize`.
pub fn run(a: LocalizeArgs) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let case = load_case(&a.folder)?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("{}: cannot create the output folder", a.out.display()))?;
    let method = match a.method {
        Method::Parametric => LocalizeMethod::Parametric,
        Method::Omp => LocalizeMethod::Omp,
        Method::Nnls => LocalizeMethod::Nnls,
    };
    // The charts are drawn beside the per-tag estimates, once the model image is known.
    let (Localized { result, .. }, drawn) =
        localize_case_beside(&case, method, a.max_tags, a.seed, t0, |model| {
            write_png(&a.out, &case, model)
        })?;
    drawn?;
    let mut result = result;
    let mut provenance = allphotons_files::provenance::Provenance::capture();
    for file in &case.files {
        provenance.add_input(file)?;
    }
    result["provenance"] = provenance.to_json();
    let text = serde_json::to_string_pretty(&result)?;
    let path = a.out.join("result.json");
    std::fs::write(&path, &text).with_context(|| format!("{}: cannot write", path.display()))?;
    if a.json {
        println!("{text}");
    } else {
        println!(
            "K = {} ({}), wall time {:.3} s",
            result["k"],
            a.method
                .to_possible_value()
                .map(|v| v.get_name().to_string())
                .unwrap_or_default(),
            result["wall_time_s"].as_f64().unwrap_or(0.0)
        );
        for t in result["tags"].as_array().into_iter().flatten() {
            println!(
                "  tag at {} m, intensity {:.4e}, uncertainty {} m, low confidence {}{}",
                t["position_m"],
                t["intensity"].as_f64().unwrap_or(0.0),
                t["uncertainty_m"],
                t["low_confidence"],
                unresolved_text(t)
            );
        }
        if let Some(b) = result["best_per_k"].as_array() {
            for c in b {
                println!(
                    "  K = {}: BIC {:.2} (background {})",
                    c["k"],
                    c["bic"].as_f64().unwrap_or(0.0),
                    c["background"].as_str().unwrap_or("")
                );
            }
        }
        println!("wrote {}", a.out.display());
    }
    Ok(())
}

/// Arguments of `synth tags`.
#[derive(Debug, Clone, Args)]
pub struct SynthTagsArgs {
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of tags (placed at random, at least 0.15 m apart) unless --positions is given.
    #[arg(long, default_value_t = 1)]
    pub tags: usize,
    /// Tag positions "x,y,z;x,y,z" in metres (overrides --tags).
    #[arg(long)]
    pub positions: Option<String>,
    /// Expected photons in the whole image.
    #[arg(long, default_value_t = 1e6)]
    pub photons: f64,
    /// Seed of the tag placement and of the Poisson draw.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Constant background as a fraction of the mean tag signal per pixel.
    #[arg(long, default_value_t = 0.0)]
    pub background: f64,
    /// Add light that reaches the wall after a bounce off a floor plane.
    #[arg(long)]
    pub clutter: bool,
    /// Floor albedo of the clutter term.
    #[arg(long, default_value_t = 0.5)]
    pub clutter_albedo: f64,
    /// Floor height (y of the floor plane), metres.
    #[arg(long, default_value_t = -0.35)]
    pub floor_y: f64,
    /// Add light that reaches the wall after a bounce off a side wall at this x (metres, outside
    /// the wall; albedo --clutter-albedo); scene.toml describes it as a [[localize.reflector]].
    #[arg(long, allow_hyphen_values = true)]
    pub side_wall_x: Option<f64>,
    /// Pixels per side.
    #[arg(long, default_value_t = 32)]
    pub pixels: usize,
    /// Side of the square wall patch, metres.
    #[arg(long, default_value_t = 0.6)]
    pub wall_size: f64,
    /// Write a planar grid into scene.toml instead of wall_points.npy.
    #[arg(long)]
    pub grid: bool,
}

impl From<SynthTagsArgs> for SynthTags {
    fn from(a: SynthTagsArgs) -> Self {
        SynthTags {
            out: a.out,
            tags: a.tags,
            positions: a.positions,
            photons: a.photons,
            seed: a.seed,
            background: a.background,
            clutter: a.clutter,
            clutter_albedo: a.clutter_albedo,
            floor_y: a.floor_y,
            side_wall_x: a.side_wall_x,
            pixels: a.pixels,
            wall_size: a.wall_size,
            grid: a.grid,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use allphotons_engine::cases::write_synth_tags;
    use allphotons_recon::localize::synth::Tag;
    use allphotons_recon::localize::Vec3;
    use serde_json::json;

    fn synth(dir: &Path, positions: &str, grid: bool) -> Vec<Tag> {
        write_synth_tags(&SynthTags::small(dir.to_owned(), positions, grid)).unwrap()
    }

    /// Parametric localization of `case` into `out`; the parsed `result.json`.
    fn localize_case(case: &Path, out: &Path) -> serde_json::Value {
        run(LocalizeArgs {
            folder: case.to_owned(),
            out: out.to_owned(),
            method: Method::Parametric,
            max_tags: 3,
            seed: 0,
            json: false,
        })
        .unwrap();
        serde_json::from_str(&std::fs::read_to_string(out.join("result.json")).unwrap()).unwrap()
    }

    /// 3-D distance of the first reported tag from `truth`, metres.
    fn first_tag_error(v: &serde_json::Value, truth: Vec3) -> f64 {
        let p: Vec<f64> = v["tags"][0]["position_m"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        (0..3)
            .map(|a| (p[a] - truth[a]).powi(2))
            .sum::<f64>()
            .sqrt()
    }

    #[test]
    fn clutter_case_describes_its_floor_and_the_fit_keeps_one_tag() {
        let tmp = tempfile::tempdir().unwrap();
        let case = tmp.path().join("case");
        let truth = write_synth_tags(&SynthTags {
            out: case.clone(),
            tags: 1,
            positions: Some("0.0,0.05,0.3".into()),
            photons: 1e7,
            seed: 4,
            background: 0.01,
            clutter: true,
            clutter_albedo: 0.5,
            floor_y: -0.35,
            side_wall_x: None,
            pixels: 16,
            wall_size: 0.6,
            grid: false,
        })
        .unwrap();
        let scene = std::fs::read_to_string(case.join("scene.toml")).unwrap();
        assert!(scene.contains("[localize.floor]"), "{scene}");
        let v = localize_case(&case, &tmp.path().join("out"));
        // The second bounce is explained by the floor term, not by a phantom tag.
        assert_eq!(v["k"], 1, "{v}");
        let albedo = v["floor_albedo"].as_f64().expect("floor term chosen");
        assert!((albedo - 0.5).abs() < 0.1, "albedo {albedo}");
        assert!(v["criteria"]
            .as_array()
            .unwrap()
            .iter()
            .any(|c| c["floor"] == false));
        let err = first_tag_error(&v, truth[0].position);
        assert!(err < 0.01, "tag error {err} m");
    }

    /// A room with a floor and a side wall (`synth tags --clutter --side-wall-x`): scene.toml
    /// describes both, the fit keeps one tag and reports both albedos by name.
    #[test]
    fn floor_and_side_wall_case_reports_both_albedos() {
        let tmp = tempfile::tempdir().unwrap();
        let case = tmp.path().join("case");
        let truth = write_synth_tags(&SynthTags {
            clutter: true,
            side_wall_x: Some(-0.35),
            photons: 1e7,
            seed: 4,
            ..SynthTags::small(case.clone(), "0.0,0.05,0.3", false)
        })
        .unwrap();
        let scene = std::fs::read_to_string(case.join("scene.toml")).unwrap();
        assert!(scene.contains("[localize.floor]"), "{scene}");
        assert!(scene.contains("[[localize.reflector]]"), "{scene}");
        let v = localize_case(&case, &tmp.path().join("out"));
        assert_eq!(v["k"], 1, "{v}");
        let albedos = v["reflector_albedos"].as_array().unwrap();
        assert_eq!(albedos.len(), 2, "{v}");
        assert_eq!(
            (albedos[0]["name"].as_str(), albedos[1]["name"].as_str()),
            (Some("floor"), Some("side wall"))
        );
        for a in albedos {
            let albedo = a["albedo"].as_f64().expect("reflector terms chosen");
            assert!((albedo - 0.5).abs() < 0.1, "albedo {albedo}");
        }
        assert_eq!(v["floor_albedo"], albedos[0]["albedo"]);
        let err = first_tag_error(&v, truth[0].position);
        assert!(err < 0.01, "tag error {err} m");
    }

    #[test]
    fn the_human_line_names_the_figure_and_the_issues() {
        let t = json!({
            "unresolved_within_m": 0.1234,
            "unresolved_direction": [0.0, -4e-5, 1.0],
            "issues": ["possibly_merged"],
        });
        assert_eq!(
            unresolved_text(&t),
            "; a second tag closer than 0.123 m (along [0.00, 0.00, 1.00]) would not be resolved [possibly_merged]"
        );
        let faint = json!({"unresolved_within_m": null, "issues": []});
        assert_eq!(
            unresolved_text(&faint),
            "; too faint to say how close a second tag could hide"
        );
        // Voxel methods have no figure.
        assert_eq!(unresolved_text(&json!({"low_confidence": false})), "");
    }

    #[test]
    fn synth_then_localize_writes_result_json() {
        let tmp = tempfile::tempdir().unwrap();
        let case = tmp.path().join("case");
        let truth = synth(&case, "0.05,-0.02,0.3", false);
        let out = tmp.path().join("out");
        let v = localize_case(&case, &out);
        assert_eq!(v["k"], 1);
        let sigma: Vec<f64> = v["tags"][0]["uncertainty_m"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        let err = first_tag_error(&v, truth[0].position);
        let s3 = sigma.iter().map(|s| s * s).sum::<f64>().sqrt();
        // Within 5 standard deviations of the Fisher uncertainty.
        assert!(err < 5.0 * s3, "error {err} vs sigma {s3}");
        // K = 1, then K = 2, which did not improve the criterion: the search stopped there
        // (max_tags 3 is not reached).
        let per_k: Vec<u64> = v["best_per_k"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c["k"].as_u64().unwrap())
            .collect();
        assert_eq!(per_k, [1, 2]);
        // The resolution figure: a separation inside the hidden volume, along a unit direction;
        // a single tag is not flagged as merged (false-alarm rate 1.35e-3 per tag).
        let t = &v["tags"][0];
        let within = t["unresolved_within_m"]
            .as_f64()
            .expect("a figure at 1e6 photons");
        assert!(within > 0.0 && within < 2.0, "unresolved_within_m {within}");
        let u: Vec<f64> = t["unresolved_direction"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        assert!((u.iter().map(|x| x * x).sum::<f64>().sqrt() - 1.0).abs() < 1e-9);
        assert!(t["merge_z"].as_f64().is_some_and(f64::is_finite));
        assert!(!t["issues"]
            .as_array()
            .unwrap()
            .iter()
            .any(|i| i == "possibly_merged"));
        assert!(out.join("localize.png").exists());
        let grid_case = tmp.path().join("grid");
        synth(&grid_case, "0.0,0.0,0.2", true);
        for (method, name) in [(Method::Omp, "omp"), (Method::Nnls, "nnls")] {
            let out = tmp.path().join(name);
            run(LocalizeArgs {
                folder: grid_case.clone(),
                out: out.clone(),
                method,
                max_tags: 2,
                seed: 0,
                json: false,
            })
            .unwrap();
            let v: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(out.join("result.json")).unwrap())
                    .unwrap();
            assert_eq!(v["method"], name);
            // One tag at a voxel centre: found within half a voxel pitch.
            let p: Vec<f64> = v["tags"][0]["position_m"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect();
            let err = (p[0].powi(2) + p[1].powi(2) + (p[2] - 0.2).powi(2)).sqrt();
            assert!(err < 0.025, "{name}: tag at {p:?}, error {err} m");
        }
    }
}
