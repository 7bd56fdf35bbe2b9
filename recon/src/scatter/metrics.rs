//! Image-quality metrics for reconstructed masks.

/// Normalises a target to [0, 1] between its 1st and 99th percentiles.
pub fn normalise(t: &[f64]) -> Vec<f64> {
    let mut s: Vec<f64> = t.iter().cloned().filter(|v| v.is_finite()).collect();
    if s.is_empty() {
        return vec![0.0; t.len()];
    }
    s.sort_by(|a, b| a.total_cmp(b));
    let q = |f: f64| s[((s.len() - 1) as f64 * f).round() as usize];
    let (lo, hi) = (q(0.01), q(0.99));
    let span = if hi > lo { hi - lo } else { 1.0 };
    t.iter()
        .map(|v| {
            if v.is_finite() {
                ((v - lo) / span).clamp(0.0, 1.0)
            } else {
                0.0
            }
        })
        .collect()
}

/// Intersection over union of `estimate > max/2` against `truth > 0.5`.
pub fn iou_half_max(estimate: &[f64], truth: &[f64]) -> f64 {
    let m = estimate.iter().cloned().fold(f64::MIN, f64::max);
    let (mut inter, mut uni) = (0usize, 0usize);
    for (&e, &t) in estimate.iter().zip(truth) {
        let (a, b) = (e > 0.5 * m, t > 0.5);
        inter += (a && b) as usize;
        uni += (a || b) as usize;
    }
    if uni == 0 {
        0.0
    } else {
        inter as f64 / uni as f64
    }
}

/// Pearson correlation between two images.
pub fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma) * (x - ma);
        sbb += (y - mb) * (y - mb);
    }
    if saa <= 0.0 || sbb <= 0.0 {
        0.0
    } else {
        sab / (saa * sbb).sqrt()
    }
}
