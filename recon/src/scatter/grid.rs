//! Sampling of a measurement: the lateral pixel grid, the time bins and the fine time grid on
//! which the continuous model is evaluated before it is averaged into bins.

/// How lateral convolutions treat the edge of the field of view.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum Lateral {
    /// Periodic on the pixel grid (the JAX reference's choice): fast, exact Fourier solves.
    Periodic,
    /// Zero-padded to twice the size: linear convolution, light may leave the field of view.
    ZeroPadded,
}

impl Lateral {
    /// The name `--lateral` and result.json use: `periodic`, `zero-padded`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Periodic => "periodic",
            Self::ZeroPadded => "zero-padded",
        }
    }
}

/// What the mask sheet is beyond the field of view (only meaningful with zero padding).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum Outside {
    /// Opaque beyond the field of view.
    Opaque,
    /// Clear beyond the field of view.
    Clear,
}

/// Instrument response in time.
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub enum Irf {
    /// No instrument blur.
    None,
    /// Gaussian of the given FWHM in ps.
    Gaussian {
        /// Full width at half maximum, ps.
        fwhm_ps: f64,
    },
    /// A measured response sampled at the bin width; it is normalised to unit sum and shifted
    /// so that its centroid sits at lag zero (t0 keeps its meaning).
    Sampled(Vec<f64>),
}

/// The sampling of one measurement.
#[derive(Clone, Debug, PartialEq)]
pub struct Grid {
    /// Rows (y).
    pub ny: usize,
    /// Columns (x).
    pub nx: usize,
    /// Time bins.
    pub nt: usize,
    /// Pixel pitch on the exit face (and the mask plane), mm.
    pub pitch_mm: f64,
    /// Bin width, ps.
    pub bin_ps: f64,
    /// Leading edge of bin 0 relative to the pulse entering the slab, ps.
    pub t0_ps: f64,
    /// Fine time samples per bin.
    pub tsub: usize,
    /// Lateral boundary treatment.
    pub lateral: Lateral,
    /// Instrument response.
    pub irf: Irf,
}

/// A discrete IRF on the fine time grid ([`Grid::irf_taps`]).
#[derive(Debug, Clone, PartialEq)]
pub struct IrfTaps {
    /// Taps on each side of lag 0: `taps[i]` is lag `i - half`.
    pub half: usize,
    /// The taps, `2 half + 1` of them, unit sum.
    pub taps: Vec<f64>,
}

impl IrfTaps {
    /// No IRF: one tap of 1 at lag 0.
    fn identity() -> Self {
        IrfTaps {
            half: 0,
            taps: vec![1.0],
        }
    }
}

impl Grid {
    /// Fine time step, ps.
    pub fn fine_step(&self) -> f64 {
        self.bin_ps / self.tsub as f64
    }

    /// Discrete IRF on fine lags `-half..=half`, unit sum (one tap of 1 for no IRF).
    pub fn irf_taps(&self) -> IrfTaps {
        let dt = self.fine_step();
        match &self.irf {
            Irf::None => IrfTaps::identity(),
            Irf::Gaussian { fwhm_ps } if *fwhm_ps <= 0.0 => IrfTaps::identity(),
            Irf::Gaussian { fwhm_ps } => {
                let sigma = fwhm_ps / (8.0 * 2f64.ln()).sqrt();
                let half = ((4.0 * sigma) / dt).ceil() as usize;
                let mut taps: Vec<f64> = (0..=2 * half)
                    .map(|i| {
                        let x = (i as f64 - half as f64) * dt;
                        (-0.5 * x * x / (sigma * sigma)).exp()
                    })
                    .collect();
                let s: f64 = taps.iter().sum();
                taps.iter_mut().for_each(|v| *v /= s);
                IrfTaps { half, taps }
            }
            Irf::Sampled(bins) => {
                // Piecewise-constant upsampling to the fine grid, then centre on the centroid.
                let fine: Vec<f64> = bins
                    .iter()
                    .flat_map(|&v| std::iter::repeat_n(v.max(0.0), self.tsub))
                    .collect();
                let s: f64 = fine.iter().sum();
                if s <= 0.0 {
                    return IrfTaps::identity();
                }
                let centroid = fine
                    .iter()
                    .enumerate()
                    .map(|(i, v)| i as f64 * v)
                    .sum::<f64>()
                    / s;
                let c = centroid.round() as usize;
                let half = c.max(fine.len() - 1 - c);
                let mut taps = vec![0.0; 2 * half + 1];
                for (i, v) in fine.iter().enumerate() {
                    taps[i + half - c] = v / s;
                }
                IrfTaps { half, taps }
            }
        }
    }

    /// Fine samples before bin 0 so that the fine grid starts at or before the pulse (t = 0),
    /// and after the last bin so the IRF sees the light that follows the window.
    pub fn padding_samples(&self) -> (usize, usize) {
        let dt = self.fine_step();
        let half = self.irf_taps().half;
        let pre = if self.t0_ps > 0.0 {
            (self.t0_ps / dt).ceil() as usize
        } else {
            0
        };
        (pre.max(half), half)
    }

    /// Number of fine samples.
    pub fn n_fine(&self) -> usize {
        let (pre, post) = self.padding_samples();
        pre + self.nt * self.tsub + post
    }

    /// Absolute time (from the pulse entering the slab) of fine sample `j`, ps.
    pub fn fine_time(&self, j: usize) -> f64 {
        let (pre, _) = self.padding_samples();
        self.t0_ps + (j as f64 - pre as f64 + 0.5) * self.fine_step()
    }

    /// Centre time of bin `b`, ps.
    pub fn bin_centre(&self, b: usize) -> f64 {
        self.t0_ps + (b as f64 + 0.5) * self.bin_ps
    }

    /// Size of the lateral convolution domain (rows, columns).
    pub fn lateral_size(&self) -> (usize, usize) {
        match self.lateral {
            Lateral::Periodic => (self.ny, self.nx),
            Lateral::ZeroPadded => (2 * self.ny, 2 * self.nx),
        }
    }

    /// Number of pixels in the field of view.
    pub fn pixels(&self) -> usize {
        self.ny * self.nx
    }
}
