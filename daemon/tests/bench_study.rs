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
        "case,method,photons,wall_s,mu_s_prime,mu_a,mu_s_prime_rel_err,mu_a_rel_err,iou,correlation,misfit_over_poisson,misfit_noise,low_confidence"
    );
    assert_eq!(lines.count(), 2, "{csv}");
    for png in ["pareto_mu_s.png", "pareto_target.png"] {
        let bytes = std::fs::read(tmp.path().join(png)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{png}");
    }
    let md = std::fs::read_to_string(tmp.path().join("pareto.md")).unwrap();
    assert!(md.contains("| synthetic | default |"), "{md}");
}
