//! The linear baselines: a voxel-grid dictionary solved by orthogonal matching pursuit (OMP), or
//! by non-negative least squares ([`nnls_localize`]).
//!
//! This is the approach the thesis compares the parametric method against (docs/design.md 4.2,
//! docs/physics-references.md D.2 last item): every voxel centre of the hidden volume is an atom,
//! the image of a unit tag there (the D.1 kernel times the pixel gain), normalised to unit length.
//! Greedy OMP adds the atom most correlated with the residual (positive correlations only, since
//! tags emit light), refits all selected atoms and the background basis by least squares, and the
//! number of atoms is chosen by BIC. For photon counts the pixels are weighted by
//! `1/sqrt(max(y, 1))` (the Poisson variance), so the weighted residual sum of squares is a
//! chi-square and BIC is `chi2 + (4 k + B) ln N` (docs/physics-references.md D.3: stop when the
//! residual reaches the noise level); for float images it is the Gaussian
//! `N ln(RSS/N) + (4 k + B) ln N`. Selected atoms in neighbouring voxels are merged into one tag at
//! their intensity-weighted centroid. Resolution is limited by the voxel pitch, which is the
//! parametric method's advantage for off-grid tags.
//!
//! Both share a weakness the tests show: the atoms are so alike that one deep voxel between two
//! tags explains most of their light, and at 1e6 photons neither resolves two tags 0.3 m deep at
//! any spacing up to 0.5 m, where the parametric fit resolves 0.1 m. NNLS can drop an atom once
//! chosen, but its minimum-chi-square solution still keeps the deep voxel and spreads the rest
//! over many shallow ones.

use super::linalg::solve_spd;
use super::model::{Background, Brightness, HiddenVolume, TagModel, Vec3, Wall};
use super::{LocalizeError, NoiseModel};

/// Largest dictionary held in memory (atoms x pixels), about 200 MB of `f32`.
const MAX_ENTRIES: usize = 50_000_000;

/// The voxel grid: voxel centres from `volume.min` to `volume.max` in steps of `pitch`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoxelGrid {
    /// The hidden volume.
    pub volume: HiddenVolume,
    /// Voxel pitch per axis, metres.
    pub pitch: Vec3,
}

impl VoxelGrid {
    /// Number of voxels per axis.
    pub fn shape(&self) -> [usize; 3] {
        let mut s = [0; 3];
        for a in 0..3 {
            let span = self.volume.max[a] - self.volume.min[a];
            s[a] = (span / self.pitch[a] + 1e-9).floor() as usize + 1;
        }
        s
    }
}

/// Unit-norm atoms for every voxel of a grid, with the background basis.
#[derive(Debug, Clone)]
pub struct VoxelDictionary {
    n_pixels: usize,
    atoms: Vec<f32>,
    norms: Vec<f64>,
    centres: Vec<Vec3>,
    index: Vec<[usize; 3]>,
    background: Background,
    basis: Vec<f64>,
}

impl VoxelDictionary {
    /// Builds the dictionary (`subpixel` footprint points per axis, as in [`TagModel`]).
    pub fn new(
        wall: &Wall,
        grid: &VoxelGrid,
        background: Background,
        subpixel: usize,
    ) -> Result<Self, LocalizeError> {
        grid.volume.validate(wall)?;
        if grid.pitch.iter().any(|p| *p <= 0.0 || !p.is_finite()) {
            return Err(LocalizeError::InvalidOption {
                name: "voxel pitch",
                reason: format!("{:?}: every axis must be > 0", grid.pitch),
            });
        }
        let shape = grid.shape();
        let n_atoms = shape[0] * shape[1] * shape[2];
        let n = wall.len();
        if n_atoms.saturating_mul(n) > MAX_ENTRIES {
            return Err(LocalizeError::InvalidOption {
                name: "voxel pitch",
                reason: format!(
                    "{n_atoms} voxels x {n} pixels is too large a dictionary; use a coarser pitch"
                ),
            });
        }
        let model = TagModel::new(wall, 1, Background::None, Brightness::Free, subpixel)?;
        let mut atoms = Vec::with_capacity(n_atoms * n);
        let mut norms = Vec::with_capacity(n_atoms);
        let mut centres = Vec::with_capacity(n_atoms);
        let mut index = Vec::with_capacity(n_atoms);
        let mut col = vec![0.0; n];
        for ix in 0..shape[0] {
            for iy in 0..shape[1] {
                for iz in 0..shape[2] {
                    let c = [
                        grid.volume.min[0] + ix as f64 * grid.pitch[0],
                        grid.volume.min[1] + iy as f64 * grid.pitch[1],
                        grid.volume.min[2] + iz as f64 * grid.pitch[2],
                    ];
                    model.evaluate(&[c[0], c[1], c[2], 1.0], &mut col);
                    let l = col.iter().map(|v| v * v).sum::<f64>().sqrt();
                    let inv = if l > 0.0 { 1.0 / l } else { 0.0 };
                    atoms.extend(col.iter().map(|v| (v * inv) as f32));
                    norms.push(l);
                    centres.push(c);
                    index.push([ix, iy, iz]);
                }
            }
        }
        Ok(Self {
            n_pixels: n,
            atoms,
            norms,
            centres,
            index,
            background,
            basis: background.basis_matrix(wall.rows(), wall.cols()),
        })
    }

    /// Number of atoms (voxels).
    pub fn len(&self) -> usize {
        self.centres.len()
    }

    /// True when the grid has no voxels.
    pub fn is_empty(&self) -> bool {
        self.centres.is_empty()
    }

    /// Voxel centres, metres.
    pub fn centres(&self) -> &[Vec3] {
        &self.centres
    }

    fn atom(&self, j: usize) -> &[f32] {
        &self.atoms[j * self.n_pixels..(j + 1) * self.n_pixels]
    }

    /// The unit atom `j` dotted with a (weighted) residual.
    fn correlation(&self, j: usize, weighted_residual: &[f64]) -> f64 {
        self.atom(j)
            .iter()
            .zip(weighted_residual)
            .map(|(a, r)| f64::from(*a) * r)
            .sum()
    }
}

/// One tag found by OMP.
#[derive(Debug, Clone, PartialEq)]
pub struct OmpTag {
    /// Position (intensity-weighted centroid of the merged voxels), metres.
    pub position: Vec3,
    /// Intensity in image units (sum over the merged atoms).
    pub intensity: f64,
    /// Number of atoms merged into this tag.
    pub atoms: usize,
}

/// The result of [`omp_localize`].
#[derive(Debug, Clone, PartialEq)]
pub struct OmpResult {
    /// Tags, brightest first.
    pub tags: Vec<OmpTag>,
    /// Number of atoms chosen by the criterion.
    pub atoms: usize,
    /// BIC for every number of atoms tried (`(atoms, value)`).
    pub criteria: Vec<(usize, f64)>,
    /// Background coefficients at the chosen solution.
    pub background_coefficients: Vec<f64>,
}

/// Runs OMP with up to `max_atoms` atoms on `image`.
pub fn omp_localize(
    dict: &VoxelDictionary,
    image: &[f64],
    max_atoms: usize,
    noise: NoiseModel,
) -> Result<OmpResult, LocalizeError> {
    let (w2, wnorm) = prepare(dict, image, max_atoms, noise)?;
    let n = dict.n_pixels;
    let nb = dict.background.n_terms();
    let mut selected: Vec<usize> = Vec::new();
    let mut best: Option<(f64, Vec<usize>, Vec<f64>)> = None;
    let mut criteria = Vec::new();
    let (mut coef, mut resid) = refit(dict, image, &selected, &w2);
    let n_f = n as f64;
    for k in 1..=max_atoms.min(dict.len()) {
        let wr: Vec<f64> = resid.iter().zip(&w2).map(|(r, w)| r * w).collect();
        let mut pick = None;
        let mut best_corr = 0.0;
        for j in 0..dict.len() {
            if selected.contains(&j) {
                continue;
            }
            let c = dict.correlation(j, &wr) * wnorm[j];
            if c > best_corr {
                best_corr = c;
                pick = Some(j);
            }
        }
        let Some(j) = pick else { break };
        selected.push(j);
        (coef, resid) = refit(dict, image, &selected, &w2);
        let rss: f64 = resid
            .iter()
            .zip(&w2)
            .map(|(r, w)| r * r * w)
            .sum::<f64>()
            .max(f64::MIN_POSITIVE);
        let penalty = (4 * k + nb) as f64 * n_f.ln();
        let bic = match noise {
            NoiseModel::Poisson => rss + penalty,
            NoiseModel::Gaussian => n_f * (rss / n_f).ln() + penalty,
        };
        criteria.push((k, bic));
        if best.as_ref().is_none_or(|b| bic < b.0) {
            best = Some((bic, selected.clone(), coef.clone()));
        }
    }
    let Some((_, sel, coef)) = best else {
        return Ok(OmpResult {
            tags: Vec::new(),
            atoms: 0,
            criteria,
            background_coefficients: coef[..nb].to_vec(),
        });
    };
    // Positive atoms only, merged where they sit in neighbouring voxels.
    let pos: Vec<(usize, f64)> = sel
        .iter()
        .zip(&coef[nb..])
        .filter(|(_, c)| **c > 0.0)
        .map(|(&j, &c)| (j, c / dict.norms[j]))
        .collect();
    let mut tags = merge_neighbours(dict, &pos);
    tags.sort_by(|a, b| b.intensity.total_cmp(&a.intensity));
    Ok(OmpResult {
        tags,
        atoms: sel.len(),
        criteria,
        background_coefficients: coef[..nb].to_vec(),
    })
}

/// Checks the inputs and returns the squared pixel weights and, per atom, the inverse of its
/// weighted norm with the background component removed.
fn prepare(
    dict: &VoxelDictionary,
    image: &[f64],
    max_atoms: usize,
    noise: NoiseModel,
) -> Result<(Vec<f64>, Vec<f64>), LocalizeError> {
    let n = dict.n_pixels;
    if image.len() != n {
        return Err(LocalizeError::ShapeMismatch {
            what: "image vs dictionary pixels",
            expected: n,
            found: image.len(),
        });
    }
    if let Some(index) = image.iter().position(|v| !v.is_finite()) {
        return Err(LocalizeError::NonFinite {
            what: "image",
            index,
        });
    }
    if max_atoms == 0 || dict.is_empty() {
        return Err(LocalizeError::InvalidOption {
            name: "max_atoms",
            reason: "need at least one atom and a non-empty grid".into(),
        });
    }
    let nb = dict.background.n_terms();
    // Squared pixel weights (inverse variances).
    let w2: Vec<f64> = match noise {
        NoiseModel::Poisson => image.iter().map(|y| 1.0 / y.max(1.0)).collect(),
        NoiseModel::Gaussian => vec![1.0; n],
    };
    // Weighted norms of the atoms with their background component removed: the residual is
    // orthogonal to the background basis, so this is the part of an atom that can explain it
    // (normalising by the full norm would penalise broad atoms, i.e. deep voxels).
    let mut btb = vec![0.0; nb * nb];
    for p in 0..n {
        for a in 0..nb {
            for b in 0..nb {
                btb[a * nb + b] += dict.basis[p * nb + a] * dict.basis[p * nb + b] * w2[p];
            }
        }
    }
    let wnorm: Vec<f64> = (0..dict.len())
        .map(|j| {
            let atom = dict.atom(j);
            let mut s = 0.0;
            let mut bta = vec![0.0; nb];
            for p in 0..n {
                let v = f64::from(atom[p]) * w2[p];
                s += v * f64::from(atom[p]);
                for a in 0..nb {
                    bta[a] += dict.basis[p * nb + a] * v;
                }
            }
            if nb > 0 {
                if let Some(x) = solve_spd(&btb, nb, &bta) {
                    s -= x.iter().zip(&bta).map(|(x, b)| x * b).sum::<f64>();
                }
            }
            if s > 0.0 {
                1.0 / s.sqrt()
            } else {
                0.0
            }
        })
        .collect();
    Ok((w2, wnorm))
}

/// Weighted residual sum of squares.
fn chi2(resid: &[f64], w2: &[f64]) -> f64 {
    resid
        .iter()
        .zip(w2)
        .map(|(r, w)| r * r * w)
        .sum::<f64>()
        .max(f64::MIN_POSITIVE)
}

/// Outer iterations of [`nnls`] at most.
const NNLS_MAX_ITERATIONS: usize = 400;

/// Weighted non-negative least squares over the atoms in `allowed` (the background free), by
/// Lawson and Hanson's active-set method (C. L. Lawson, R. J. Hanson, *Solving Least Squares
/// Problems*, 1974, ch. 23, algorithm NNLS). An atom enters while it could lower the chi-square by
/// more than one (normalised correlation with the residual above 1), so noise is not fitted
/// atom by atom. Returns the atoms with positive coefficients, the coefficients (background
/// first) and the residual.
fn nnls(
    dict: &VoxelDictionary,
    y: &[f64],
    w2: &[f64],
    wnorm: &[f64],
    allowed: &[usize],
) -> (Vec<usize>, Vec<f64>, Vec<f64>) {
    let nb = dict.background.n_terms();
    let mut passive: Vec<usize> = Vec::new();
    let mut in_set = vec![false; dict.len()];
    let mut barred = vec![false; dict.len()];
    let (mut coef, mut resid) = refit(dict, y, &passive, w2);
    for _ in 0..NNLS_MAX_ITERATIONS {
        let wr: Vec<f64> = resid.iter().zip(w2).map(|(r, w)| r * w).collect();
        let mut pick = None;
        let mut best = 1.0;
        for &j in allowed {
            if in_set[j] || barred[j] {
                continue;
            }
            let c = dict.correlation(j, &wr) * wnorm[j];
            if c > best {
                best = c;
                pick = Some(j);
            }
        }
        let Some(j) = pick else { break };
        passive.push(j);
        in_set[j] = true;
        let mut x: Vec<f64> = coef[nb..].to_vec();
        x.push(0.0);
        loop {
            let (z, r) = refit(dict, y, &passive, w2);
            if z[nb..].iter().all(|v| *v > 0.0) {
                (coef, resid) = (z, r);
                break;
            }
            // Move from x towards z until the first coefficient reaches zero; drop it.
            let mut alpha: f64 = 1.0;
            for (xi, zi) in x.iter().zip(&z[nb..]) {
                if *zi <= 0.0 {
                    alpha = alpha.min(xi / (xi - zi));
                }
            }
            let scale = x.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
            let mut keep_p = Vec::new();
            let mut keep_x = Vec::new();
            for (i, (&atom, zi)) in passive.iter().zip(&z[nb..]).enumerate() {
                let v = x[i] + alpha * (zi - x[i]);
                if v > 1e-12 * scale {
                    keep_p.push(atom);
                    keep_x.push(v);
                } else {
                    in_set[atom] = false;
                    if atom == j {
                        // Entered and left at once (rounding): never try it again.
                        barred[atom] = true;
                    }
                }
            }
            passive = keep_p;
            x = keep_x;
            if passive.is_empty() {
                (coef, resid) = refit(dict, y, &passive, w2);
                break;
            }
        }
    }
    (passive, coef, resid)
}

/// The voxel baseline by non-negative least squares: NNLS over the whole dictionary, positive
/// atoms in neighbouring voxels merged into candidate tags, and the number of tags (1 to
/// `max_tags`, brightest candidates first, each refit by NNLS on its own atoms) chosen by the
/// same BIC as [`omp_localize`] with four parameters per tag. Unlike greedy OMP it can drop an
/// atom chosen early (e.g. one deep voxel between two tags) once better ones explain its light.
///
/// `criteria` holds `(tags, BIC)` for every number of tags tried.
pub fn nnls_localize(
    dict: &VoxelDictionary,
    image: &[f64],
    max_tags: usize,
    noise: NoiseModel,
) -> Result<OmpResult, LocalizeError> {
    let (w2, wnorm) = prepare(dict, image, max_tags, noise)?;
    let nb = dict.background.n_terms();
    let n_f = dict.n_pixels as f64;
    let all: Vec<usize> = (0..dict.len()).collect();
    let (sel, coef, resid) = nnls(dict, image, &w2, &wnorm, &all);
    let intensities = |sel: &[usize], coef: &[f64]| -> Vec<(usize, f64)> {
        sel.iter()
            .zip(&coef[nb..])
            .map(|(&j, &c)| (j, c / dict.norms[j]))
            .collect()
    };
    // Candidates ranked by the light they put on the wall (the coefficient of a unit-norm
    // atom), not by intensity, which favours deep, dim voxels.
    let contribution: std::collections::HashMap<usize, f64> = sel
        .iter()
        .copied()
        .zip(coef[nb..].iter().copied())
        .collect();
    let mut candidates: Vec<(f64, Vec<usize>)> = clusters(dict, &intensities(&sel, &coef))
        .into_iter()
        .map(|(_, atoms)| (atoms.iter().map(|j| contribution[j]).sum::<f64>(), atoms))
        .collect();
    candidates.sort_by(|a, b| b.0.total_cmp(&a.0));
    let bic = |tags: usize, resid: &[f64]| {
        let penalty = (4 * tags + nb) as f64 * n_f.ln();
        match noise {
            NoiseModel::Poisson => chi2(resid, &w2) + penalty,
            NoiseModel::Gaussian => n_f * (chi2(resid, &w2) / n_f).ln() + penalty,
        }
    };
    let (_, bg_coef, bg_resid) = nnls(dict, image, &w2, &wnorm, &[]);
    let mut criteria = vec![(0, bic(0, &bg_resid))];
    let mut best: (f64, Vec<OmpTag>, usize, Vec<f64>) =
        (criteria[0].1, Vec::new(), 0, bg_coef[..nb].to_vec());
    for m in 1..=max_tags.min(candidates.len()) {
        let allowed: Vec<usize> = candidates[..m]
            .iter()
            .flat_map(|(_, atoms)| atoms.iter().copied())
            .collect();
        let (sel, coef, resid) = if m == candidates.len() {
            (sel.clone(), coef.clone(), resid.clone())
        } else {
            nnls(dict, image, &w2, &wnorm, &allowed)
        };
        let mut tags: Vec<OmpTag> = clusters(dict, &intensities(&sel, &coef))
            .into_iter()
            .map(|(t, _)| t)
            .collect();
        tags.sort_by(|a, b| b.intensity.total_cmp(&a.intensity));
        let value = bic(tags.len(), &resid);
        criteria.push((m, value));
        if value < best.0 {
            best = (value, tags, sel.len(), coef[..nb].to_vec());
        }
    }
    Ok(OmpResult {
        tags: best.1,
        atoms: best.2,
        criteria,
        background_coefficients: best.3,
    })
}

/// Groups atoms `(index, intensity)` that sit in neighbouring voxels (26-connectivity, by
/// union-find) into tags at their intensity-weighted centroids.
fn merge_neighbours(dict: &VoxelDictionary, pos: &[(usize, f64)]) -> Vec<OmpTag> {
    clusters(dict, pos).into_iter().map(|(t, _)| t).collect()
}

/// [`merge_neighbours`] with the atoms of each tag.
fn clusters(dict: &VoxelDictionary, pos: &[(usize, f64)]) -> Vec<(OmpTag, Vec<usize>)> {
    let mut parent: Vec<usize> = (0..pos.len()).collect();
    fn root(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    for a in 0..pos.len() {
        for b in a + 1..pos.len() {
            let (ia, ib) = (dict.index[pos[a].0], dict.index[pos[b].0]);
            if (0..3).all(|x| ia[x].abs_diff(ib[x]) <= 1) {
                let (ra, rb) = (root(&mut parent, a), root(&mut parent, b));
                parent[rb] = ra;
            }
        }
    }
    let mut tags: Vec<OmpTag> = Vec::new();
    let mut members: Vec<Vec<usize>> = Vec::new();
    let mut roots: Vec<usize> = Vec::new();
    for a in 0..pos.len() {
        let r = root(&mut parent, a);
        let t = match roots.iter().position(|x| *x == r) {
            Some(t) => t,
            None => {
                roots.push(r);
                tags.push(OmpTag {
                    position: [0.0; 3],
                    intensity: 0.0,
                    atoms: 0,
                });
                members.push(Vec::new());
                tags.len() - 1
            }
        };
        let (j, w) = pos[a];
        let c = dict.centres[j];
        let tag = &mut tags[t];
        for x in 0..3 {
            tag.position[x] += w * c[x];
        }
        tag.intensity += w;
        tag.atoms += 1;
        members[t].push(j);
    }
    for t in &mut tags {
        for x in 0..3 {
            t.position[x] /= t.intensity;
        }
    }
    tags.into_iter().zip(members).collect()
}

/// Weighted least squares (weights `w2`) over the background basis and the selected atoms;
/// returns the coefficients (background first) and the residual.
fn refit(
    dict: &VoxelDictionary,
    y: &[f64],
    selected: &[usize],
    w2: &[f64],
) -> (Vec<f64>, Vec<f64>) {
    let n = dict.n_pixels;
    let nb = dict.background.n_terms();
    let m = nb + selected.len();
    let column = |c: usize, p: usize| -> f64 {
        if c < nb {
            dict.basis[p * nb + c]
        } else {
            f64::from(dict.atom(selected[c - nb])[p])
        }
    };
    let mut ata = vec![0.0; m * m];
    let mut aty = vec![0.0; m];
    for p in 0..n {
        for a in 0..m {
            let va = column(a, p) * w2[p];
            aty[a] += va * y[p];
            for b in a..m {
                ata[a * m + b] += va * column(b, p);
            }
        }
    }
    for a in 0..m {
        for b in 0..a {
            ata[a * m + b] = ata[b * m + a];
        }
    }
    let coef = if m == 0 {
        Vec::new()
    } else {
        solve_spd(&ata, m, &aty).unwrap_or_else(|| vec![0.0; m])
    };
    let resid = (0..n)
        .map(|p| y[p] - (0..m).map(|c| coef[c] * column(c, p)).sum::<f64>())
        .collect();
    (coef, resid)
}
