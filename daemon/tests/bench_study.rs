//! `allphotons bench scatter-pareto` on a tiny case: the CSV has its header and the charts and
//! the markdown summary are written (no timing is asserted).

use std::process::Command;

#[test]
fn scatter_pareto_writes_csv_png_and_markdown() {
    let tmp = tempfile::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_allphotons"))
        .args([
            "bench",
            "scatter-pareto",
            "--out",
            tmp.path().to_str().unwrap(),
            "--pixels",
            "8",
            "--bins",
            "24",
            "--photons",
            "1e5",
            "--repeat",
            "1",
            "--no-mc",
            "--only",
            "default,time-averaged",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let csv = std::fs::read_to_string(tmp.path().join("pareto.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(
        lines.next().unwrap(),
        "case,method,photons,wall_s,mu_s_prime,mu_a,mu_s_prime_rel_err,mu_a_rel_err,iou,correlation,misfit_over_poisson,misfit_noise,low_confidence,image_pairs,count_dispersion,bias_statistic,bias_sigma,bias_z,model_bias"
    );
    assert_eq!(lines.count(), 2, "{csv}");
    for png in ["pareto_mu_s.png", "pareto_target.png"] {
        let bytes = std::fs::read(tmp.path().join(png)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{png}");
    }
    let md = std::fs::read_to_string(tmp.path().join("pareto.md")).unwrap();
    assert!(md.contains("| synthetic | default |"), "{md}");
    // The charts again from the CSV alone (PNG and SVG).
    for png in ["pareto_mu_s.png", "pareto_target.png"] {
        std::fs::remove_file(tmp.path().join(png)).unwrap();
        std::fs::remove_file(tmp.path().join(png).with_extension("svg")).unwrap();
    }
    let o = Command::new(env!("CARGO_BIN_EXE_allphotons"))
        .args(["bench", "charts", "--dir", tmp.path().to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        String::from_utf8_lossy(&o.stdout).starts_with("drew 2 charts"),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    for png in ["pareto_mu_s.png", "pareto_target.png"] {
        let bytes = std::fs::read(tmp.path().join(png)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{png}");
        let svg = std::fs::read_to_string(tmp.path().join(png).with_extension("svg")).unwrap();
        assert!(svg.contains("wall time (s)"), "{png}: {svg}");
    }
}

/// Column `name` of a CSV's rows where `filter` holds.
fn column(csv: &str, name: &str, filter: impl Fn(&[&str], &[&str]) -> bool) -> Vec<String> {
    let mut lines = csv.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let i = head.iter().position(|h| *h == name).unwrap();
    lines
        .map(|l| l.split(',').collect::<Vec<_>>())
        .filter(|r| filter(&head, r))
        .map(|r| r[i].to_owned())
        .collect()
}

fn cell<'a>(head: &[&str], row: &'a [&str], name: &str) -> &'a str {
    row[head.iter().position(|h| *h == name).unwrap()]
}

/// The tag half of the CI regression subset (`bench tags --ci`, a few seconds): accuracy bounds
/// that must not get worse. One tag at 1e6 photons within 2 sqrt(CRB) (24 Poisson draws); K
/// chosen right on two random scenes each of 1, 2 and 3 tags at 1e7 photons; the floor term
/// keeps one tag within 2 sqrt(CRB) under a floor bounce of albedo 0.5; the parametric fit beats
/// OMP on a 6 cm grid.
#[test]
fn tag_regression_subset_stays_within_its_bounds() {
    let tmp = tempfile::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_allphotons"))
        .args([
            "bench",
            "tags",
            "--ci",
            "--draws",
            "6",
            "--only",
            "pareto,photons,order,clutter",
            "--out",
            tmp.path().to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let read = |f: &str| std::fs::read_to_string(tmp.path().join(f)).unwrap();
    let param = |h: &[&str], r: &[&str]| cell(h, r, "method").starts_with("parametric");
    let photons = read("tags_photons.csv");
    let ratio: f64 = column(&photons, "ratio_to_crb", param)[0].parse().unwrap();
    assert!(ratio <= 2.0, "one-tag RMS / sqrt(CRB) = {ratio}\n{photons}");
    let order = read("tags_order.csv");
    let chosen = column(&order, "k_chosen", param);
    let truth = column(&order, "k_true", param);
    assert_eq!(chosen.len(), 6, "{order}");
    assert_eq!(chosen, truth, "K chosen vs true\n{order}");
    let clutter = read("tags_clutter.csv");
    let floor = |h: &[&str], r: &[&str]| cell(h, r, "method").ends_with("+floor");
    let e: f64 = column(&clutter, "rms_error_m", floor)[0].parse().unwrap();
    let c: f64 = column(&clutter, "sqrt_crb_m", floor)[0].parse().unwrap();
    let k: f64 = column(&clutter, "k_correct_fraction", floor)[0]
        .parse()
        .unwrap();
    assert!(e <= 2.0 * c && k == 1.0, "{clutter}");
    let pareto = read("tags_pareto.csv");
    let err = |p: &str| -> f64 {
        column(&pareto, "rms_error_m", |h, r| {
            cell(h, r, "method").starts_with(p)
        })[0]
            .parse()
            .unwrap()
    };
    assert!(err("parametric") < err("OMP"), "{pareto}");
    assert!(read("tags.md").contains("K selection"));
}
