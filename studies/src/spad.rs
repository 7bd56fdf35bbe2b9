//! `allphotons bench spad`: SPAD frame decoding + histogramming on one core, in timestamps
//! (photons) per second. Figures are printed, never asserted.
//!
//! Frames are full 32 x 32, 16-bit, with the 16-byte footer (the format of
//! `drivers::codec::spad`), with random 10-bit codes from a fixed seed; `--occupancy` is the
//! fraction of pixels holding a photon (1 = every pixel, the worst case per frame).
//! Two paths are timed: decode into a `Frame` then histogram it, and the fused
//! `Histogram::add_raw16` that reads the bytes straight into the histogram.

use std::time::Instant;

use allphotons_drivers::codec::spad::{Footer, Frame, FrameFormat, Histogram, PIXELS};
use rand::{Rng, SeedableRng};
use serde_json::json;

/// Goal from the issue: timestamps per second per core.
const GOAL: f64 = 3e8;

/// Options of `bench spad` (the flags of the same names).
#[derive(Debug, Clone, PartialEq)]
pub struct SpadOptions {
    /// Frames per pass.
    pub frames: usize,
    /// Fraction of pixels with a photon in each frame (0-1).
    pub occupancy: f64,
    /// Passes per figure (the median is reported).
    pub repeat: usize,
    /// Code distribution: `uniform` over 1-1023 (worst case for the cache) or `pulse` (a
    /// 20-code-wide Gaussian peak at code 600 with an exponential tail, like a TCSPC decay).
    pub codes: String,
    /// Print JSON.
    pub json: bool,
}

/// (median, best) of the pass times: on a shared machine the best pass is the closer
/// estimate of one uncontended core.
fn median_best(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(|a, b| a.total_cmp(b));
    (v[v.len() / 2], v[0])
}

/// Runs `bench spad`.
pub fn spad(a: SpadOptions) -> anyhow::Result<()> {
    anyhow::ensure!(
        (0.0..=1.0).contains(&a.occupancy),
        "--occupancy must lie in [0, 1], got {}",
        a.occupancy
    );
    anyhow::ensure!(a.frames > 0, "--frames must be at least 1");
    let pulse = match a.codes.as_str() {
        "pulse" => true,
        "uniform" => false,
        other => anyhow::bail!("--codes must be uniform or pulse, got {other}"),
    };
    let normal = rand_distr::Normal::new(600.0f64, 20.0).expect("valid normal");
    let tail = rand_distr::Exp::new(1.0f64 / 60.0).expect("valid exponential");
    let fmt = FrameFormat::FULL16;
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    let mut wire = Vec::with_capacity(a.frames * fmt.frame_len());
    let mut photons_per_pass = 0u64;
    for i in 0..a.frames {
        let mut f = Frame::empty();
        for p in f.pixels.iter_mut() {
            if rng.gen::<f64>() < a.occupancy {
                *p = if pulse {
                    // Reverse start-stop: later photons have smaller codes.
                    let t = rng.sample(normal) - rng.sample(tail);
                    t.round().clamp(1.0, 1023.0) as u16
                } else {
                    rng.gen_range(1..1024)
                };
                photons_per_pass += 1;
            }
        }
        f.footer = Some(Footer {
            frame_count: i as u32,
            ..Footer::default()
        });
        f.encode(&fmt, &mut wire);
    }
    let len = fmt.frame_len();
    let time = |f: &mut dyn FnMut()| {
        median_best(
            (0..a.repeat.max(1))
                .map(|_| {
                    let t = Instant::now();
                    f();
                    t.elapsed().as_secs_f64()
                })
                .collect(),
        )
    };
    let mut hist = Histogram::default();
    let mut frame = Frame::empty();
    let two_step = time(&mut || {
        for chunk in wire.chunks_exact(len) {
            frame
                .decode_into(&fmt, chunk)
                .expect("benchmark frames are well formed");
            hist.add(&frame);
        }
    });
    let fused = time(&mut || {
        for chunk in wire.chunks_exact(len) {
            hist.add_raw16(chunk)
                .expect("benchmark frames are well formed");
        }
    });
    let rate = |s: f64| photons_per_pass as f64 / s;
    let fps = |s: f64| a.frames as f64 / s;
    let pixel_rate = |s: f64| (a.frames * PIXELS) as f64 / s;
    let figures = |(median, best): (f64, f64)| {
        json!({
            "median_seconds": median,
            "best_seconds": best,
            "timestamps_per_s": rate(median),
            "timestamps_per_s_best": rate(best),
            "pixel_values_per_s": pixel_rate(median),
            "frames_per_s": fps(median),
        })
    };
    if a.json {
        println!(
            "{}",
            json!({
                "frames": a.frames,
                "pixels_per_frame": PIXELS,
                "occupancy": a.occupancy,
                "codes": a.codes,
                "timestamps_per_pass": photons_per_pass,
                "decode_then_histogram": figures(two_step),
                "fused_histogram": figures(fused),
                "goal_timestamps_per_s": GOAL,
            })
        );
    } else {
        println!(
            "SPAD decode + histogram, one core: {} frames of 32x32 16-bit + footer, occupancy {:.2}, {} codes ({} timestamps)",
            a.frames, a.occupancy, a.codes, photons_per_pass
        );
        println!(
            "  (median of {} passes; best pass in brackets)",
            a.repeat.max(1)
        );
        for (name, (s, best)) in [
            ("decode then histogram", two_step),
            ("fused add_raw16", fused),
        ] {
            println!(
                "  {name:<22} {:>9.3e} timestamps/s [{:.3e}]  {:>9.3e} pixel values/s  {:>8.0} frames/s  ({:.2}x goal 3e8 [{:.2}x])",
                rate(s),
                rate(best),
                pixel_rate(s),
                fps(s),
                rate(s) / GOAL,
                rate(best) / GOAL
            );
        }
    }
    Ok(())
}
