//! Parametric localization with model-order selection.
//!
//! For K = 1, 2, ... up to `max_tags` (stopping after the first K that does not improve the
//! criterion, so a one-tag scene costs the fits of K = 1 and 2 only) the tag model is fitted
//! from several starts seeded from the image
//! (local maxima of the smoothed image and of the residual of the K-1 fit, with the depth guessed
//! from the spot width: FWHM ~ 1.533 h, docs/design.md 4.2 / docs/physics-references.md D.1), plus
//! random starts in the hidden volume; on images of 48 x 48 pixels or more the starts run on the
//! 2x2-binned image. The best start is polished at full resolution with the start background, then
//! (after all K) refitted with every other candidate background and, when reflectors of known
//! geometry are given (a floor, side walls, a ceiling), once more with their explicit second-bounce
//! terms, one free albedo per reflector, all of them together (the albedos' non-negative
//! least-squares values start the fit). Every (K, background, reflectors) model is scored by the
//! same criterion, BIC (docs/physics-references.md D.3, Schwarz 1978):
//! `-2 ln L + p ln N`, evaluated as the Poisson deviance `2 sum (mu - y + y ln(y/mu))` plus
//! `p ln N` (the deviance differs from `-2 ln L` by a constant that does not depend on the model),
//! or `N ln(RSS/N) + p ln N` for least squares. The pair with the smallest value wins, so a scene
//! gets only the tags, background and floor terms its image supports. Starts and candidates that
//! clearly cannot beat the best start or the best criterion so far are given up early
//! (`LmSettings::give_up`); they are reported as not converged.
//!
//! False alarms (an extra tag on a scene of K tags), calibrated by simulation: on null scenes of
//! one and two random tags (24 x 24 pixels, 1e6 photons, 1 % background, K free up to 5) K + 1 or
//! more was chosen in 0 of 200 fits each, so the rate is below 1.5 % per fit at 95 % confidence;
//! the penalty `4 ln N` (25.4 there) puts it near 2e-3 (`recon/tests/localize.rs`,
//! `k_selection_false_alarms_on_null_scenes_are_rare`). Merges (too few tags) are the other
//! side, which the resolution figure describes.
//!
//! The room gate ([`LocalizeOptions::room_gate`], the command line's default where scene.toml
//! describes no reflector): the room search (module `room`) costs 20-30 plain fits, so a screen
//! decides whether it runs. Residuals cannot tell a room from tags (phantom tags absorb a room's
//! light), so the screen fits planes' shapes: on the image binned 2x2 until a side is below 32
//! pixels (64 x 64 becomes 16 x 16), 12 coarse planes (4 edges x [`room::GATE_OFFSETS_M`],
//! [`room::GATE_PATCHES`] cells, the transfer exact only within one cell of a pixel) are each
//! screened with the tag positions held ([`Search::screen`]) and the best is fitted with
//! everything but its offset ([`GATE_ITERATIONS`] Levenberg-Marquardt iterations on the binned
//! image). Two statistics, each a fall of `-2 ln L` against the same model without the plane
//! fitted the same way: `added`, the plane beside the tags of the constant-background fit of the
//! plain best K (a room's light that a smooth background took), and `statistic`, the plane in
//! place of each tag of the plain best fit in turn (for K >= 2: is a tag a phantom of a room).
//! It fires on either ([`ROOM_GATE_ADDED_THRESHOLD`], [`ROOM_GATE_THRESHOLD`]) and the search
//! then runs with up to two planes. Calibrated by simulation (16 x 16 and 64 x 64 pixels, 1e6
//! photons, 1 % background; the ignored `room_gate_statistics_on_clear_scenes_and_rooms` in
//! `recon/tests/localize.rs` prints them): on 230 clear scenes of one or two tags `added` was at most 11.9;
//! replacing a real tag cost 76 or more. The test `the_room_gate_rarely_fires_on_clear_scenes`
//! holds the rate on clear scenes of 1 and 2 tags to the stated 2 % (it fires on 0 of 100 and
//! 1 of 100, the one a plain fit with a phantom). On the undescribed-room study (floor and left
//! wall, 16 x 16 pixels, 1e6 photons) it fires in 9 of 10 one-tag scenes and 7 of 10 two-tag
//! ones: K right in 8/10 and 10/10, RMS error 1.89 and 1.31 sqrt(CRB) (the search always on:
//! 9/10 and 10/10, 1.80 and 1.49). It costs about 3 ms on a 64 x 64 image of one tag (its
//! planes 2.4 ms), a tenth of the K-free fit there, and 1.10x on the whole `localize` process
//! (docs/bench/tags.md). Stated, not covered: its thresholds are calibrated at 1e6 photons;
//! at higher budgets a phantom's replacement cost grows with the light and the `statistic` test
//! misses more (the `added` one does not depend on the budget under the null).
//!
//! Per-tag uncertainty is the square root of the diagonal of the inverse Fisher information at the
//! estimate, `F = J^T diag(1/mu) J` for Poisson counts (docs/physics-references.md D.4),
//! `J^T J / sigma^2` with `sigma^2 = RSS/(N - p)` for least squares.

use super::linalg::{inverse_spd, solve_spd};
use super::lm::{self, Fit, LmSettings, NoiseModel, SameBasin};
use super::merge::{resolutions, Resolution, SplitProbe, Z_MERGED};
use super::model::{
    kernel, kernel_grad, norm, Background, Brightness, FloorPlane, HiddenVolume, Normals,
    Reflector, ReflectorTerms, TagModel, Vec3, Wall,
};
use super::room::{self, LearnedReflector, RoomFrame, RoomSide};
use super::{check_image, LocalizeError, SplitMix};

/// Settings of [`localize`].
#[derive(Debug, Clone, PartialEq)]
pub struct LocalizeOptions {
    /// Largest number of tags tried (K = 1..=max_tags). Default 5.
    pub max_tags: usize,
    /// Noise model of the image. Default Poisson (photon counts).
    pub noise: NoiseModel,
    /// Background models competing with each other by the criterion. Default: all four levels.
    pub backgrounds: Vec<Background>,
    /// Brightness model. Default free intensities.
    pub brightness: Brightness,
    /// Where tags may be (wall frame, metres).
    pub volume: HiddenVolume,
    /// Footprint points per pixel axis in the final fits (1..=4). Default 2.
    pub subpixel: usize,
    /// Random starts per K in addition to the seeded ones. Default 1.
    pub random_starts: usize,
    /// Seed of the random starts.
    pub seed: u64,
    /// Iteration limit per Levenberg-Marquardt run. Default 200.
    pub max_iterations: usize,
    /// A tag is low-confidence when its 3-D standard deviation exceeds this fraction of its
    /// distance to the wall. Default 0.1.
    pub max_relative_sigma: f64,
    /// A tag is low-confidence when its intensity is below this many standard deviations.
    /// Default 5.
    pub min_intensity_snr: f64,
    /// A floor (or side wall) of known geometry whose second bounce may light the wall. When
    /// set, every (K, background) model is also tried with the floor term (albedo free, >= 0),
    /// and the criterion decides whether the image supports it. Default none.
    pub floor: Option<FloorPlane>,
    /// Further reflectors of known geometry (side walls, a ceiling, or a floor given as a
    /// rectangle). Together with [`floor`](Self::floor) (first, named "floor") they form the
    /// model's second-bounce terms, one free albedo (>= 0) each: every (K, background) model is
    /// also tried with all of them, and the criterion decides whether the image supports them.
    /// Default none.
    pub reflectors: Vec<Reflector>,
    /// Whether each tag gets its resolution figure and the merged-tag check
    /// ([`TagEstimate::unresolved_within`], [`ConfidenceIssue::PossiblyMerged`]); they cost a
    /// few refits per tag. Default true.
    pub resolution: bool,
    /// Most reflectors of unknown pose the room search may add (module `room`): planes beyond
    /// the wall's edges whose offset and albedo are fitted, each kept only where the criterion
    /// prefers it; for a room nobody described. 0 (the default) turns the search off unless
    /// [`room_gate`](Self::room_gate) fires: it costs 0.5-0.8 s on a 16 x 16 image of a room and
    /// 20-30 times a plain fit's time on a clear scene (0.1 s at 16 x 16, 0.8 s at 64 x 64
    /// pixels, measured on two loaded cores), so it is asked for or gated.
    pub learned_reflectors: usize,
    /// Whether, with [`learned_reflectors`](Self::learned_reflectors) at 0, a cheap screen (the
    /// room gate, [`RoomGate`]) decides whether the room search runs anyway, with up to two
    /// planes: it fires when a plane beyond one of the wall's edges explains light that the
    /// plain best fit's tags, held where they are, do not. The command line sets it when
    /// scene.toml describes no reflector and says nothing of `learned_reflectors`. Default
    /// false.
    pub room_gate: bool,
}

impl LocalizeOptions {
    /// Defaults for a given hidden volume.
    pub fn new(volume: HiddenVolume) -> Self {
        Self {
            max_tags: 5,
            noise: NoiseModel::Poisson,
            backgrounds: Background::ALL.to_vec(),
            brightness: Brightness::Free,
            volume,
            subpixel: 2,
            random_starts: 1,
            seed: 0,
            max_iterations: 200,
            max_relative_sigma: 0.1,
            min_intensity_snr: 5.0,
            floor: None,
            reflectors: Vec::new(),
            resolution: true,
            learned_reflectors: 0,
            room_gate: false,
        }
    }

    /// Every reflector of the model's second-bounce terms, in parameter order: the floor (named
    /// "floor") first, then [`reflectors`](Self::reflectors).
    pub fn all_reflectors(&self) -> Vec<Reflector> {
        self.floor
            .map(Reflector::from)
            .into_iter()
            .chain(self.reflectors.iter().cloned())
            .collect()
    }
}

/// The fitted albedo of one reflector.
#[derive(Debug, Clone, PartialEq)]
pub struct ReflectorAlbedo {
    /// The reflector's name ("floor" for [`LocalizeOptions::floor`]).
    pub name: String,
    /// Its albedo, or `None` when the chosen model has no reflector terms.
    pub albedo: Option<f64>,
}

/// Why a tag estimate is flagged low-confidence.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum ConfidenceIssue {
    /// The Fisher information is singular: the data do not pin the tag down.
    FisherSingular,
    /// The fit ended on the boundary of the hidden volume.
    AtVolumeBound,
    /// The position uncertainty is large compared with the distance to the wall.
    LargeUncertainty,
    /// The intensity is not clearly above zero.
    WeakIntensity,
    /// The fit did not converge within the iteration limit.
    NotConverged,
    /// The model does not explain the image: the Poisson deviance exceeds its expectation
    /// `N - p` by more than 5 standard deviations `sqrt(2 (N - p))`, a sign of light the model
    /// lacks (e.g. a second bounce off a floor), which biases every tag.
    PoorFit,
    /// The residual carries the shape of this tag split in two: the matched filter of a split
    /// (its leading-order image change, less what the fit and any richer background offered
    /// could absorb) exceeds [`Z_MERGED`](super::merge::Z_MERGED) standard deviations along one
    /// of the check's directions (the `merge` module docs). A second tag may hide inside this
    /// one; [`TagEstimate::unresolved_within`] says how close.
    PossiblyMerged,
}

impl ConfidenceIssue {
    /// Name used in reports.
    pub fn name(self) -> &'static str {
        match self {
            ConfidenceIssue::FisherSingular => "fisher_singular",
            ConfidenceIssue::AtVolumeBound => "at_volume_bound",
            ConfidenceIssue::LargeUncertainty => "large_uncertainty",
            ConfidenceIssue::WeakIntensity => "weak_intensity",
            ConfidenceIssue::NotConverged => "not_converged",
            ConfidenceIssue::PoorFit => "poor_fit",
            ConfidenceIssue::PossiblyMerged => "possibly_merged",
        }
    }
}

/// One localized tag.
#[derive(Debug, Clone, PartialEq)]
pub struct TagEstimate {
    /// Position, metres (wall frame).
    pub position: Vec3,
    /// Intensity `J` in image units: counts per unit gain times m^2 (the wall gain carries the
    /// albedo/pi and the camera response).
    pub intensity: f64,
    /// Standard deviation per axis from the Fisher information, metres. When the information is
    /// singular this is the size of the hidden volume (and the tag is low-confidence).
    pub sigma: Vec3,
    /// Standard deviation of the intensity.
    pub intensity_sigma: f64,
    /// Distance in front of the wall along its mean normal, metres.
    pub clearance: f64,
    /// How close a second tag could hide inside this one, metres: the separation below which a
    /// pair of equal tags sharing this tag's light is not expected to be separated by K
    /// selection at this photon budget and background (the expected deviance of the split stays
    /// below the BIC penalty of the extra tag, against every background offered; the `merge`
    /// module docs), along the direction the data constrain least for a split. In a fit with
    /// several tags (free intensities) it is the neighbour's figure instead: the separation at
    /// which this tag and its nearest neighbour would merge, along their axis, from the full
    /// K-tag model with every other parameter free (the `merge` module docs, "Neighbours").
    /// `None` when the split never reaches the penalty in front of the wall and within the
    /// hidden volume's diagonal (the tag is too faint to say), or the Fisher information is
    /// singular.
    pub unresolved_within: Option<f64>,
    /// The split direction (unit, wall frame, largest component positive) of
    /// [`unresolved_within`](Self::unresolved_within): for a tag alone in front of a planar wall
    /// about the wall normal, the line of sight; with neighbours, the axis to the nearest one.
    pub unresolved_direction: Option<Vec3>,
    /// The merge statistic: the largest one-sided z of the residual against this tag's split
    /// templates (a standard normal for a single tag); above
    /// [`Z_MERGED`](super::merge::Z_MERGED) the tag is flagged
    /// [`ConfidenceIssue::PossiblyMerged`]. `None` when the information is singular.
    pub merge_z: Option<f64>,
    /// True when any issue below is present.
    pub low_confidence: bool,
    /// What made the estimate low-confidence.
    pub issues: Vec<ConfidenceIssue>,
}

/// The score of one (K, background) model.
#[derive(Debug, Clone, PartialEq)]
pub struct OrderCandidate {
    /// Number of tags.
    pub k: usize,
    /// Background model.
    pub background: Background,
    /// Whether the model has the second-bounce terms (the floor and every other reflector).
    pub floor: bool,
    /// Reflectors of unknown pose the model learned (module `room`); their offsets count
    /// in [`n_params`](Self::n_params).
    pub learned_reflectors: usize,
    /// Number of free parameters.
    pub n_params: usize,
    /// BIC (smaller is better); for Poisson up to a model-independent constant.
    pub criterion: f64,
    /// Poisson deviance, or residual sum of squares for least squares.
    pub misfit: f64,
    /// Whether the fit converged.
    pub converged: bool,
    /// Whether the fit was stopped early because it could not beat the best model found so far
    /// (its criterion is then an upper bound).
    pub given_up: bool,
}

/// The room gate's outcome ([`LocalizeOptions::room_gate`]): its statistic against its
/// threshold, and whether the room search ran for it.
#[derive(Debug, Clone, PartialEq)]
pub struct RoomGate {
    /// The fall of `-2 ln L` (the deviance, for Poisson counts) from the plain best fit of K
    /// tags to K - 1 tags and the coarse plane that best replaces its cheapest tag, on the
    /// binned image: near zero or positive when that tag is a phantom standing in for a room's
    /// light, large and negative when it is a tag (see [`ROOM_GATE_THRESHOLD`]). `None` when
    /// the plain best fit has one tag: there is no phantom to replace.
    pub statistic: Option<f64>,
    /// The statistic above which the gate fires ([`ROOM_GATE_THRESHOLD`]).
    pub threshold: f64,
    /// The fall of `-2 ln L` from the constant-background fit of the plain best fit's K tags
    /// to the same tags and the coarse plane that best adds to them, on the binned image: the
    /// light of a room that the plain best fit took for a smooth background.
    pub added: Option<f64>,
    /// The value of [`added`](Self::added) above which the gate fires
    /// ([`ROOM_GATE_ADDED_THRESHOLD`]).
    pub added_threshold: f64,
    /// Whether it fired, so that the room search ran.
    pub fired: bool,
    /// The edge and offset (metres) of the plane that gained most.
    pub side: Option<RoomSide>,
    /// See [`side`](Self::side).
    pub offset_m: Option<f64>,
}

/// The result of [`localize`].
#[derive(Debug, Clone, PartialEq)]
pub struct Localization {
    /// Tags, brightest first.
    pub tags: Vec<TagEstimate>,
    /// Chosen background model.
    pub background: Background,
    /// Its coefficients (counts; basis of [`Background::basis`]).
    pub background_coefficients: Vec<f64>,
    /// Laser-spot efficiency `eta` when [`Brightness::LaserSpot`] is used.
    pub spot_efficiency: Option<f64>,
    /// Floor albedo ([`LocalizeOptions::floor`]) when the chosen model has the second-bounce
    /// terms.
    pub floor_albedo: Option<f64>,
    /// Every reflector of [`LocalizeOptions::all_reflectors`] with its albedo (`None` each when
    /// the chosen model has no second-bounce terms).
    pub reflector_albedos: Vec<ReflectorAlbedo>,
    /// The reflectors of unknown pose the chosen model learned from the image (module `room`),
    /// with their offsets and albedos; empty when it learned none.
    pub learned_reflectors: Vec<LearnedReflector>,
    /// The room gate's outcome when it ran ([`LocalizeOptions::room_gate`]), `None` otherwise.
    pub room_gate: Option<RoomGate>,
    /// Every model tried, in order of K then background.
    pub candidates: Vec<OrderCandidate>,
    /// Noise model used.
    pub noise: NoiseModel,
    /// The model image at the estimate.
    pub model_image: Vec<f64>,
    /// Number of Levenberg-Marquardt runs.
    pub fits: usize,
    /// Total Levenberg-Marquardt iterations.
    pub iterations: usize,
}

impl Localization {
    /// Chosen number of tags.
    pub fn k(&self) -> usize {
        self.tags.len()
    }

    /// The candidate with the smallest criterion for each K, in order of K.
    pub fn best_per_k(&self) -> Vec<&OrderCandidate> {
        let kmax = self.candidates.iter().map(|c| c.k).max().unwrap_or(0);
        (1..=kmax)
            .filter_map(|k| {
                self.candidates
                    .iter()
                    .filter(|c| c.k == k)
                    .min_by(|a, b| a.criterion.total_cmp(&b.criterion))
            })
            .collect()
    }
}

fn criterion(noise: NoiseModel, cost: f64, n: usize, p: usize) -> (f64, f64) {
    let n_f = n as f64;
    match noise {
        NoiseModel::Poisson => (2.0 * cost + p as f64 * n_f.ln(), 2.0 * cost),
        NoiseModel::Gaussian => {
            let rss = (2.0 * cost).max(f64::MIN_POSITIVE);
            (n_f * (rss / n_f).ln() + p as f64 * n_f.ln(), rss)
        }
    }
}

/// The Fisher information of `model` at `theta` (`n_params x n_params`, row-major).
///
/// Poisson: `F = J^T diag(1/mu) J` (docs/physics-references.md D.4); pixels with a vanishing mean
/// carry no information. Gaussian: `J^T J / sigma2`.
pub fn fisher_information(
    model: &TagModel,
    theta: &[f64],
    noise: NoiseModel,
    sigma2: f64,
) -> Vec<f64> {
    let np = model.n_params();
    let n = model.n_pixels();
    let mut mu = vec![0.0; n];
    let mut jac = vec![0.0; n * np];
    model.evaluate_with_jacobian(theta, &mut mu, &mut jac);
    let w = fisher_weights(&mu, noise, sigma2);
    let mut f = vec![0.0; np * np];
    lm::weighted_gram(&jac, n, np, &w, &mut f);
    f
}

/// The per-pixel weights of the Fisher information at means `mu`: `1/mu` (Poisson; 0 where the
/// mean vanishes) or `1/sigma2` (Gaussian).
pub(crate) fn fisher_weights(mu: &[f64], noise: NoiseModel, sigma2: f64) -> Vec<f64> {
    mu.iter()
        .map(|&m| match noise {
            NoiseModel::Poisson if m > 0.0 => 1.0 / m,
            NoiseModel::Poisson => 0.0,
            NoiseModel::Gaussian => 1.0 / sigma2,
        })
        .collect()
}

/// Localizes the tags in `image` (row-major, one value per wall pixel).
///
/// Tries K = 1..=`max_tags` with every background in `options.backgrounds`, and returns the
/// model with the smallest BIC together with every candidate's score.
pub fn localize(
    wall: &Wall,
    image: &[f64],
    options: &LocalizeOptions,
) -> Result<Localization, LocalizeError> {
    select(wall, image, options)?.finish()
}

/// The model [`select`] chose, before its per-tag estimates: its model image is known, the
/// uncertainties, resolution figures and confidence flags are what [`Selected::finish`]
/// computes (a few refits per tag). Split so that a caller can use the model image, for
/// example to draw it, while the estimates are computed.
#[derive(Debug)]
pub struct Selected<'a> {
    wall: &'a Wall,
    image: &'a [f64],
    options: &'a LocalizeOptions,
    all_reflectors: Vec<Reflector>,
    model: TagModel,
    fit: Fit,
    known: bool,
    learned_reflectors: Vec<LearnedReflector>,
    room_gate: Option<RoomGate>,
    candidates: Vec<OrderCandidate>,
    fits: usize,
    iterations: usize,
}

/// The first step of [`localize`]: tries K = 1..=`max_tags` with every background and
/// chooses the model with the smallest criterion; [`Selected::finish`] gives its tags.
pub fn select<'a>(
    wall: &'a Wall,
    image: &'a [f64],
    options: &'a LocalizeOptions,
) -> Result<Selected<'a>, LocalizeError> {
    check_image(wall, image, options.noise)?;
    options.volume.validate(wall)?;
    if !(1..=10).contains(&options.max_tags) {
        return Err(LocalizeError::InvalidOption {
            name: "max_tags",
            reason: format!("{}; use 1 to 10", options.max_tags),
        });
    }
    if options.backgrounds.is_empty() {
        return Err(LocalizeError::InvalidOption {
            name: "backgrounds",
            reason: "give at least one background model".into(),
        });
    }
    let mut backgrounds = options.backgrounds.clone();
    backgrounds.sort();
    backgrounds.dedup();
    let mut search = Search::new(wall, image, options)?;
    // Multi-starts on large images run on the 2x2-binned image (a quarter of the pixels, sums of
    // Poisson counts are Poisson counts); the best start is then polished at full resolution.
    let coarse = (wall.rows() >= BIN_MIN_PIXELS && wall.cols() >= BIN_MIN_PIXELS)
        .then(|| bin2(wall, image))
        .transpose()?;
    let (seed_wall, seed_image) = match &coarse {
        Some((w, y)) => (w, y.as_slice()),
        None => (wall, image),
    };
    let mut seeder = Search::new(seed_wall, seed_image, options)?;
    // Best polished fit per (K, background), and per K the best of them.
    // Columns: backgrounds, then the same backgrounds with the floor term.
    let nbg = backgrounds.len();
    let all_reflectors = options.all_reflectors();
    let terms = (!all_reflectors.is_empty())
        .then(|| ReflectorTerms::new(wall, &all_reflectors))
        .transpose()?;
    let floor_variants = usize::from(terms.is_some());
    // Then the same backgrounds with reflectors the room search learned.
    let room_column = nbg * (1 + floor_variants);
    let mut table: Vec<Vec<Option<Scored>>> =
        vec![vec![None; room_column + nbg]; options.max_tags + 1];
    // Multi-start runs use a constant background (dark counts) when it is offered: it is well
    // conditioned, whereas a far tag and a quadratic background can trade off along a long
    // valley.
    let start_bg = if backgrounds.contains(&Background::Constant) {
        Background::Constant
    } else {
        backgrounds[0]
    };
    let start_i = backgrounds.iter().position(|b| *b == start_bg).unwrap_or(0);
    // Forward pass: K = 1, 2, ... each seeded from the image and from the K-1 solution, polished
    // with the start background only.
    let mut prev: Option<Scored> = None;
    // Per K, the fit poorer backgrounds start from (the best start, or its full-resolution
    // polish when the starts ran on the binned image).
    let mut starts: Vec<Option<(TagModel, Fit)>> = vec![None; options.max_tags + 1];
    // Early stop: the forward pass goes on to K + 1 only while K improved the best criterion
    // so far. An extra tag that explains nothing costs its p ln N penalty (4 ln N, ~33 on
    // 64 x 64 pixels) against a deviance gain of order chi-square(4), so past the scene's K
    // the criterion rises; the later passes then cover K up to the one that rose.
    let mut k_top = options.max_tags;
    let mut best_forward = f64::INFINITY;
    for k in 1..=options.max_tags {
        let start_model = TagModel::new(seed_wall, k, start_bg, options.brightness, 1)?;
        let mut best_start: Option<Fit> = None;
        for theta0 in seeder.starts(k, prev.as_ref(), &start_model) {
            // A start that cannot reach the best start's cost is not followed to its end.
            let give_up = best_start.as_ref().map_or(f64::INFINITY, |b| b.cost);
            let fit =
                seeder.run_unless_seen(&start_model, &theta0, 40, give_up, best_start.as_ref());
            if fit.cost.is_finite() && best_start.as_ref().is_none_or(|b| fit.cost < b.cost) {
                best_start = Some(fit);
            }
        }
        let Some(start) = best_start else { continue };
        let model = TagModel::new(wall, k, start_bg, options.brightness, options.subpixel)?;
        let mut theta0 = convert_background(&start_model, &start.theta, &model);
        if coarse.is_some() {
            // Binned background coefficients are sums over four pixels.
            theta0 = search.refit_background(&model, &theta0);
        }
        let fit = search.run(&model, &theta0, options.max_iterations, f64::INFINITY);
        table[k][start_i] = Scored::new(model, fit, options.noise, image.len());
        let Some(polished) = table[k][start_i].clone() else {
            continue;
        };
        if polished.criterion >= best_forward {
            k_top = k;
            break;
        }
        best_forward = polished.criterion;
        if coarse.is_some() {
            // The K+1 starts are seeded on the binned image from this solution.
            let theta = seeder.refit_background(
                &start_model,
                &convert_background(&polished.model, &polished.fit.theta, &start_model),
            );
            prev = Scored::unfitted(start_model, theta, seed_image, options.noise);
            starts[k] = Some((polished.model, polished.fit));
        } else {
            prev = Some(polished);
            starts[k] = Some((start_model, start));
        }
    }
    // Background pass: every other background for every K, richer ones each from the previous
    // polished fit (nested models, so the cost never rises along the chain), then poorer ones
    // from the start. A candidate that cannot beat the best criterion found so far is given up
    // once that is clear (see `LmSettings::give_up`).
    let n_f = image.len() as f64;
    for k in 1..=k_top {
        let (Some((start_model, start)), Some(first)) =
            (starts[k].clone(), table[k][start_i].clone())
        else {
            continue;
        };
        let mut chain: Option<(TagModel, Vec<f64>)> = Some((first.model, first.fit.theta));
        let order: Vec<usize> = (0..backgrounds.len())
            .filter(|&i| backgrounds[i] > start_bg)
            .chain(
                (0..backgrounds.len())
                    .filter(|&i| backgrounds[i] < start_bg)
                    .rev(),
            )
            .collect();
        for i in order {
            let bg = backgrounds[i];
            let model = TagModel::new(wall, k, bg, options.brightness, options.subpixel)?;
            let theta0 = match (&chain, bg > start_bg) {
                (Some((from, theta)), true) => convert_background(from, theta, &model),
                _ => search.refit_background(
                    &model,
                    &convert_background(&start_model, &start.theta, &model),
                ),
            };
            let give_up = give_up_cost(&table, options.noise, n_f, model.n_params());
            let fit = search.run(&model, &theta0, options.max_iterations, give_up);
            if bg > start_bg && fit.cost.is_finite() {
                chain = Some((model.clone(), fit.theta.clone()));
            }
            table[k][i] = Scored::new(model, fit, options.noise, image.len());
        }
    }
    // Reflector pass: every (K, background) model again with the second-bounce terms of every
    // reflector, from its fit with the albedos at their least-squares values.
    if let Some(terms) = &terms {
        for k in 1..=k_top {
            for i in 0..nbg {
                let Some(from) = table[k][i].clone() else {
                    continue;
                };
                let model = TagModel::new(
                    wall,
                    k,
                    from.model.background(),
                    options.brightness,
                    options.subpixel,
                )?
                .with_terms(terms.clone())?;
                let theta0 = search.add_floor(&from, &model);
                let give_up = give_up_cost(&table, options.noise, n_f, model.n_params());
                let fit = search.run(&model, &theta0, options.max_iterations, give_up);
                table[k][nbg + i] = Scored::new(model, fit, options.noise, image.len());
            }
        }
    }
    // Room pass: where the best model of a K does not explain the image, reflectors of unknown
    // pose beyond the wall's edges (module `room`), each kept only while the criterion improves.
    // With the search not asked for, the room gate may ask for it (two planes at most).
    let mut gate = None;
    let mut room_max = options.learned_reflectors;
    if room_max == 0 && options.room_gate {
        // The plain best fit: no reflector terms (the gate's planes are on the binned wall).
        let best = table
            .iter()
            .flatten()
            .flatten()
            .filter(|s| !s.model.has_floor() && s.learned.is_empty())
            .min_by(|a, b| a.criterion.total_cmp(&b.criterion));
        if let Some(best) = best {
            let start = table[best.model.k()][start_i].as_ref();
            let g = room_gate(wall, image, options, best, start)?;
            if g.fired {
                room_max = 2;
            }
            gate = Some(g);
        }
    }
    if room_max > 0 {
        let frame = RoomFrame::new(wall, &options.volume);
        // The screened planes, per side and grid offset, computed once.
        let grid: Vec<Vec<ReflectorTerms>> = RoomSide::ALL
            .iter()
            .map(|&side| {
                room::OFFSETS_M
                    .iter()
                    .map(|&o| {
                        ReflectorTerms::new(wall, &[frame.plane(side, o, room::Cells::Screen)])
                    })
                    .collect::<Result<Vec<_>, _>>()
            })
            .collect::<Result<_, _>>()?;
        // A room's light is what phantom tags stand in for, so the scene has no more tags than
        // the best model without a learned room.
        let k_room = table
            .iter()
            .filter_map(|row| best_of(row))
            .min_by(|a, b| a.criterion.total_cmp(&b.criterion))
            .map_or(0, |b| b.model.k());
        for k in 1..=k_room.min(k_top) {
            // From the start background's fit (a constant floor: the room's light, not a smooth
            // background, is to explain the rest).
            let mut froms: Vec<Scored> = table[k][start_i].iter().cloned().collect();
            // And from the K + 1 fit less the tag that costs least, the phantom that stood in
            // for the room's light: the tags it leaves were fitted with that light accounted
            // for, where the K fit's carry its bias.
            if let Some(more) = table.get(k + 1).and_then(|row| row[start_i].as_ref()) {
                if let Some(theta) = search.best_drop(more) {
                    let model =
                        TagModel::new(wall, k, start_bg, options.brightness, options.subpixel)?;
                    froms.extend(Scored::unfitted(model, theta, image, options.noise));
                }
            }
            for from in froms {
                let learned = search.learn_room(&from, &frame, &grid, room_max, &table)?;
                // The room was searched over a constant floor; with the room's light accounted
                // for, the image may need another background (often none at all): each learned
                // room refitted with every other background, the planes where they were found.
                // Each room enters the table before its refits, so that they are given up
                // against it; a poorer background (nested: the cost cannot fall) is not fitted
                // when even the room's cost with its fewer parameters cannot win.
                let keep = |table: &mut Vec<Vec<Option<Scored>>>, scored: Scored| {
                    let i = backgrounds
                        .iter()
                        .position(|b| *b == scored.model.background())
                        .unwrap_or(0);
                    let slot = &mut table[k][room_column + i];
                    if slot
                        .as_ref()
                        .is_none_or(|old| scored.criterion < old.criterion)
                    {
                        *slot = Some(scored);
                    }
                };
                for scored in learned {
                    keep(&mut table, scored.clone());
                    for &bg in backgrounds
                        .iter()
                        .filter(|b| **b != scored.model.background())
                    {
                        let model =
                            TagModel::new(wall, k, bg, options.brightness, options.subpixel)?
                                .with_terms(scored.model.terms().clone())?;
                        let p = model.n_params() + scored.learned.len();
                        let extra = room_choice_penalty(scored.learned.len());
                        if bg < scored.model.background()
                            && !scored.fit.gave_up
                            && criterion(options.noise, scored.fit.cost, image.len(), p).0 + extra
                                >= best_criterion(&table)
                        {
                            continue;
                        }
                        let at = scored.model.background_offset();
                        let mut theta = scored.fit.theta[..at].to_vec();
                        theta.extend(std::iter::repeat_n(0.0, bg.n_terms()));
                        let theta0 = search.refit_background(&model, &theta);
                        let give_up = give_up_cost_with(&table, options.noise, n_f, p, extra);
                        let fit = search.run(&model, &theta0, options.max_iterations, give_up);
                        if let Some(refit) = Scored::with_learned(
                            model,
                            fit,
                            options.noise,
                            image.len(),
                            scored.learned.clone(),
                        ) {
                            keep(&mut table, refit);
                        }
                    }
                }
            }
        }
    }
    // Backward pass: drop the tag of the best K solution that costs least, refit with K-1; this
    // removes phantoms that the forward pass kept and finds K-1 solutions it missed.
    for k in (2..=k_top).rev() {
        let Some(from) = best_of(&table[k]) else {
            continue;
        };
        let Some(theta0) = search.best_drop(&from) else {
            continue;
        };
        let bg = from.model.background();
        let mut model = TagModel::new(wall, k - 1, bg, options.brightness, options.subpixel)?;
        let column = if from.learned.is_empty() {
            nbg * usize::from(from.model.has_floor())
        } else {
            room_column
        };
        if from.model.has_floor() {
            model = model.with_terms(from.model.terms().clone())?;
        }
        let give_up = give_up_cost(
            &table,
            options.noise,
            n_f,
            model.n_params() + from.learned.len(),
        );
        let fit = search.run(&model, &theta0, options.max_iterations, give_up);
        if let (Some(new), Some(i)) = (
            Scored::with_learned(model, fit, options.noise, image.len(), from.learned.clone()),
            backgrounds
                .iter()
                .position(|b| *b == bg)
                .map(|i| i + column),
        ) {
            if table[k - 1][i]
                .as_ref()
                .is_none_or(|old| new.criterion < old.criterion)
            {
                table[k - 1][i] = Some(new);
            }
        }
    }
    let mut candidates = Vec::new();
    for row in &table {
        for s in row.iter().flatten() {
            candidates.push(OrderCandidate {
                k: s.model.k(),
                background: s.model.background(),
                floor: s.has_known_reflectors(),
                learned_reflectors: s.learned.len(),
                n_params: s.n_params(),
                criterion: s.criterion,
                misfit: s.misfit,
                converged: s.fit.converged,
                given_up: s.fit.gave_up,
            });
        }
    }
    let best = table
        .iter()
        .filter_map(|row| best_of(row))
        .min_by(|a, b| a.criterion.total_cmp(&b.criterion));
    let best = best.ok_or(LocalizeError::NoFit)?;
    let known = best.has_known_reflectors();
    let learned_reflectors: Vec<LearnedReflector> = {
        let albedos = best.model.albedos(&best.fit.theta);
        let first = albedos.len() - best.learned.len();
        best.learned
            .iter()
            .zip(&albedos[first..])
            .map(|(l, a)| LearnedReflector {
                albedo: *a,
                ..l.clone()
            })
            .collect()
    };
    let Scored { model, fit, .. } = best;
    Ok(Selected {
        wall,
        image,
        options,
        all_reflectors,
        model,
        fit,
        known,
        learned_reflectors,
        room_gate: gate,
        candidates,
        fits: search.fits + seeder.fits,
        iterations: search.iterations + seeder.iterations,
    })
}

impl Selected<'_> {
    /// The chosen model's image (expected counts per pixel), as
    /// [`Localization::model_image`] will hold it.
    pub fn model_image(&self) -> &[f64] {
        &self.fit.mu
    }

    /// The second step of [`localize`]: the chosen model's tags with their uncertainties,
    /// resolution figures and confidence flags, brightest first.
    pub fn finish(self) -> Result<Localization, LocalizeError> {
        let Selected {
            wall,
            image,
            options,
            all_reflectors,
            model,
            fit,
            known,
            learned_reflectors,
            room_gate,
            candidates,
            fits,
            iterations,
        } = self;
        let tags = tag_estimates(wall, image, &model, &fit, options)?;
        let mut order: Vec<usize> = (0..tags.len()).collect();
        order.sort_by(|&a, &b| tags[b].intensity.total_cmp(&tags[a].intensity));
        let tags = order.into_iter().map(|i| tags[i].clone()).collect();
        Ok(Localization {
            tags,
            background: model.background(),
            background_coefficients: model.background_coefficients(&fit.theta).to_vec(),
            spot_efficiency: match model.brightness() {
                Brightness::LaserSpot { .. } => Some(fit.theta[3 * model.k()]),
                _ => None,
            },
            floor_albedo: options
                .floor
                .and(model.floor_offset())
                .filter(|_| known)
                .map(|f| fit.theta[f]),
            reflector_albedos: all_reflectors
                .iter()
                .enumerate()
                .map(|(i, r)| ReflectorAlbedo {
                    name: r.name.clone(),
                    albedo: known.then(|| model.albedos(&fit.theta)[i]),
                })
                .collect(),
            learned_reflectors,
            room_gate,
            candidates,
            noise: options.noise,
            model_image: fit.mu,
            fits,
            iterations,
        })
    }
}

/// A polished fit with its criterion.
#[derive(Debug, Clone)]
struct Scored {
    model: TagModel,
    fit: Fit,
    criterion: f64,
    misfit: f64,
    /// The reflectors of unknown pose among the model's reflector terms (the last ones), their
    /// albedos not yet filled in; their offsets are parameters of the criterion.
    learned: Vec<LearnedReflector>,
}

impl Scored {
    fn new(model: TagModel, fit: Fit, noise: NoiseModel, n: usize) -> Option<Self> {
        Self::with_learned(model, fit, noise, n, Vec::new())
    }

    /// `model` at `theta` scored on `y` as it stands, without a fit.
    fn unfitted(model: TagModel, theta: Vec<f64>, y: &[f64], noise: NoiseModel) -> Option<Self> {
        let mut mu = vec![0.0; y.len()];
        model.evaluate(&theta, &mut mu);
        let cost = lm::cost(noise, y, &mu);
        let fit = Fit {
            theta,
            mu,
            cost,
            iterations: 0,
            converged: true,
            gave_up: false,
        };
        Self::new(model, fit, noise, y.len())
    }

    fn with_learned(
        model: TagModel,
        fit: Fit,
        noise: NoiseModel,
        n: usize,
        learned: Vec<LearnedReflector>,
    ) -> Option<Self> {
        if !fit.cost.is_finite() {
            return None;
        }
        let p = model.n_params() + learned.len();
        let (criterion, misfit) = self::criterion(noise, fit.cost, n, p);
        let criterion = criterion + room_choice_penalty(learned.len());
        Some(Self {
            model,
            fit,
            criterion,
            misfit,
            learned,
        })
    }

    /// Free parameters, a learned reflector's offset included.
    fn n_params(&self) -> usize {
        self.model.n_params() + self.learned.len()
    }

    /// Whether the model holds the terms of the known reflectors (all of them, first).
    fn has_known_reflectors(&self) -> bool {
        self.model.n_reflectors() > self.learned.len()
    }
}

/// What the criterion adds for a model with `m` learned planes: `2 ln C(4, m)`, the prior
/// weight of one choice of sides among the wall's four edges. BIC approximates `-2 ln p(y | M)`;
/// with model priors the quantity compared is `-2 ln p(y | M) - 2 ln p(M)` (Kass and Raftery,
/// "Bayes factors", J. Am. Stat. Assoc. 90, 773-795, 1995), here with a uniform prior over the
/// choices of sides, so that "one plane somewhere" weighs as much as any one plain model. The
/// search tries every edge; without this the best of four noise fits competes with a single
/// smooth background. (Measured without it: in one bare-room draw of 21 a far plane beat the
/// linear background by 0.7.)
fn room_choice_penalty(m: usize) -> f64 {
    let sides = room::RoomSide::ALL.len();
    let choices: usize = (0..m).map(|i| sides - i).product::<usize>() / (1..=m).product::<usize>();
    2.0 * (choices.max(1) as f64).ln()
}

/// The room gate fires when [`RoomGate::statistic`] exceeds this (deviance units; negative: a
/// plane in a tag's place may cost up to 60 units more than the tag at this screen's
/// resolution, as the full search's finer planes, fitted offsets and full-resolution fits gain
/// back). Calibrated by simulation at 1e6 photons (module docs, "The room gate"): replacing a
/// real tag of a clear scene cost 76 or more in 330 scenes (the two above it were phantoms of
/// plain fits that chose K + 1); replacing the cheapest tag of an undescribed room's plain fit
/// cost 5-50 where the gate fired on it, 82 in the one phantom it missed.
pub const ROOM_GATE_THRESHOLD: f64 = -60.0;

/// The room gate also fires when [`RoomGate::added`] exceeds this (deviance units): for a
/// plane's one-sided albedo, `P(chi2_1 > 12) / 2 = 2.7e-4` per plane, below 3.2e-3 over the
/// gate's 12 (Bonferroni); on clear scenes (module docs) the largest of 230 was 11.9.
pub const ROOM_GATE_ADDED_THRESHOLD: f64 = 12.0;

/// The room gate's planes integrate the transfer exactly only within this many cell sizes of
/// a pixel (the models' 3), their centres standing for them beyond.
const GATE_NEAR_CELLS: f64 = 1.0;

/// Levenberg-Marquardt iterations of the room gate's fits.
const GATE_ITERATIONS: usize = 30;

/// The room gate bins the image 2x2 until a side is below this many pixels (64 x 64 pixels
/// become 16 x 16).
const GATE_BIN_PIXELS: usize = 32;

/// The room gate ([`LocalizeOptions::room_gate`]): whether a plane beyond one of the wall's
/// edges explains light that `best`, the plain best fit, leaves unexplained. On the image
/// binned below [`GATE_BIN_PIXELS`] a side, with `best`'s tag positions held (and, for K >= 2,
/// those of `best` less its cheapest tag, the phantom that may stand in for a room's light),
/// each of the planes of [`room::GATE_OFFSETS_M`] beyond each edge ([`room::GATE_PATCHES`]
/// cells) is screened: intensities, albedo and background by least squares
/// ([`Search::screen`]). The statistic is the largest fall of `-2 ln L` from the held fit of
/// `best`'s K tags without a plane to a held fit with one.
fn room_gate(
    wall: &Wall,
    image: &[f64],
    options: &LocalizeOptions,
    best: &Scored,
    start: Option<&Scored>,
) -> Result<RoomGate, LocalizeError> {
    let mut binned: Option<(Wall, Vec<f64>)> = None;
    loop {
        let (w, y) = match &binned {
            Some((w, y)) => (w, y.as_slice()),
            None => (wall, image),
        };
        if w.rows() < GATE_BIN_PIXELS || w.cols() < GATE_BIN_PIXELS {
            break;
        }
        let next = bin2(w, y)?;
        binned = Some(next);
    }
    let (gate_wall, gate_image) = match &binned {
        Some((w, y)) => (w, y.as_slice()),
        None => (wall, image),
    };
    let n = gate_image.len();
    let mut gate = Search::new(gate_wall, gate_image, options)?;
    let frame = RoomFrame::new(wall, &options.volume);
    let mut planes = Vec::with_capacity(RoomSide::ALL.len() * room::GATE_OFFSETS_M.len());
    for side in RoomSide::ALL {
        for offset in room::GATE_OFFSETS_M {
            let plane = frame.plane(side, offset, room::Cells::Gate);
            let terms = ReflectorTerms::with_near(gate_wall, &[plane], GATE_NEAR_CELLS)?;
            planes.push((side, offset, terms));
        }
    }
    let k = best.model.k();
    // `k` tags at the positions (and brightness) of `theta`'s first entries, held, with
    // `background`; the brightness and background by least squares. The model and its
    // parameters.
    let held = |gate: &Search<'_>,
                k: usize,
                background: Background,
                theta: &[f64]|
     -> Result<(TagModel, Vec<f64>), LocalizeError> {
        let model = TagModel::new(gate_wall, k, background, options.brightness, 1)?;
        let mut t = theta[..3 * k + model.n_brightness()].to_vec();
        t.extend(std::iter::repeat_n(0.0, background.n_terms()));
        let images = LinearImages::new(&model, &t);
        let group: Vec<usize> = (3 * k..model.n_params()).collect();
        let (zero, cols) = images.columns(&t, &group);
        gate.solve_columns(&zero, &cols, &mut t, &group, model.background_offset());
        Ok((model, t))
    };
    // A held model fitted on the binned image as the plane's models are (so that the
    // statistics measure the plane, not the binning): its criterion without a penalty
    // (`-2 ln L` up to a constant).
    let fitted = |gate: &mut Search<'_>, model: &TagModel, t: &[f64]| -> f64 {
        let fit = gate.run(model, t, GATE_ITERATIONS, f64::INFINITY);
        criterion(options.noise, fit.cost, n, 0).0
    };
    let mut tried: Vec<(TagModel, Vec<f64>, f64)> = Vec::new();
    // Added: the plane beside the tags of the constant-background fit of `best`'s K (a room's
    // light that a smooth background absorbed in `best`).
    if let Some(start) = start {
        let (model, theta) = held(&gate, k, start.model.background(), &start.fit.theta)?;
        let plain = fitted(&mut gate, &model, &theta);
        tried.push((model, theta, plain));
    }
    // Replaced: each tag of `best` in turn replaced by the plane.
    let mut replaced_from = tried.len();
    if k >= 2 {
        let (model, theta) = held(&gate, k, best.model.background(), &best.fit.theta)?;
        let plain = fitted(&mut gate, &model, &theta);
        let t = &best.fit.theta;
        for drop in 0..k {
            let mut theta = Vec::with_capacity(4 * k);
            for j in (0..k).filter(|j| *j != drop) {
                theta.extend_from_slice(&t[3 * j..3 * j + 3]);
            }
            match options.brightness {
                Brightness::Free => {
                    theta.extend((0..k).filter(|j| *j != drop).map(|j| t[3 * k + j]))
                }
                Brightness::LaserSpot { .. } => theta.push(t[3 * k]),
            }
            let (model, theta) = held(&gate, k - 1, best.model.background(), &theta)?;
            tried.push((model, theta, plain));
        }
    } else {
        replaced_from = usize::MAX;
    }
    let mut added: Option<(f64, RoomSide, f64)> = None;
    let mut replaced: Option<(f64, RoomSide, f64)> = None;
    for (i, (model, mut theta, plain)) in tried.into_iter().enumerate() {
        theta.insert(model.background_offset(), 0.0);
        // The plane that screens best from these positions, then everything but its offset
        // fitted (a few iterations on the binned image: the tags were fitted without the
        // plane's light, and move once it is the plane's).
        let mut screened: Option<(f64, RoomSide, f64, TagModel, Vec<f64>)> = None;
        for (side, offset, terms) in &planes {
            let terms = model.terms().concat(&[terms])?;
            let (cost, with, t) = gate.screen(&model, terms, &theta)?;
            if cost.is_finite() && screened.as_ref().is_none_or(|s| cost < s.0) {
                screened = Some((cost, *side, *offset, with, t));
            }
        }
        let Some((_, side, offset, with, t)) = screened else {
            continue;
        };
        let fit = gate.run(&with, &t, GATE_ITERATIONS, f64::INFINITY);
        let gain = plain - criterion(options.noise, fit.cost, n, 0).0;
        if !gain.is_finite() {
            continue;
        }
        let slot = if i >= replaced_from {
            &mut replaced
        } else {
            &mut added
        };
        if slot.is_none_or(|(g, ..)| gain > g) {
            *slot = Some((gain, side, offset));
        }
    }
    let fired_added = added.is_some_and(|a| a.0 > ROOM_GATE_ADDED_THRESHOLD);
    let fired_replaced = replaced.is_some_and(|r| r.0 > ROOM_GATE_THRESHOLD);
    let top = if fired_replaced || (!fired_added && replaced.is_some()) {
        replaced
    } else {
        added
    };
    Ok(RoomGate {
        statistic: replaced.map(|r| r.0),
        threshold: ROOM_GATE_THRESHOLD,
        added: added.map(|a| a.0),
        added_threshold: ROOM_GATE_ADDED_THRESHOLD,
        fired: fired_added || fired_replaced,
        side: top.map(|t| t.1),
        offset_m: top.map(|t| t.2),
    })
}

/// The room search fits a plane in full when holding the tag positions already lowers the
/// deviance by this much per plane (a chi-square unit: the positions, free, then gain more, as
/// they no longer need to carry the plane's light).
const ROOM_SCREEN_GAIN: f64 = 1.0;

/// The most transfer values (8 bytes each) the room search keeps in its plane cache.
const ROOM_CACHE_VALUES: usize = 1 << 24;

/// Rounds of the room search's turns (offsets by line search, then the rest by a full fit).
const ROOM_ROUNDS: usize = 5;

/// How precisely a learned plane's offset is searched, metres: the millimetre by which the
/// rounds of the room search judge it settled.
const OFFSET_TOLERANCE_M: f64 = 1e-3;

/// Most new offsets (each a plane's transfer built anew) one line search of an offset tries.
const OFFSET_EVALUATIONS: usize = 6;

/// Images at least this many pixels on both sides run their multi-starts on the 2x2-binned
/// image.
const BIN_MIN_PIXELS: usize = 48;

/// The 2x2-binned wall and image (an odd last row or column is left out): wall points and
/// normals are averaged, gains and counts summed, so a tag's intensity keeps its units.
fn bin2(wall: &Wall, image: &[f64]) -> Result<(Wall, Vec<f64>), LocalizeError> {
    let (rows, cols) = (wall.rows() / 2, wall.cols() / 2);
    let wc = wall.cols();
    let n = rows * cols;
    let mut points = Vec::with_capacity(n);
    let mut normals = Vec::with_capacity(n);
    let mut gain = Vec::with_capacity(n);
    let mut y = Vec::with_capacity(n);
    for r in 0..rows {
        for c in 0..cols {
            let idx = [
                2 * r * wc + 2 * c,
                2 * r * wc + 2 * c + 1,
                (2 * r + 1) * wc + 2 * c,
                (2 * r + 1) * wc + 2 * c + 1,
            ];
            let mut p = [0.0; 3];
            let mut nrm = [0.0; 3];
            for &i in &idx {
                for a in 0..3 {
                    p[a] += 0.25 * wall.points()[i][a];
                    nrm[a] += wall.normals()[i][a];
                }
            }
            points.push(p);
            normals.push(nrm);
            gain.push(idx.iter().map(|&i| wall.gain()[i]).sum());
            y.push(idx.iter().map(|&i| image[i]).sum());
        }
    }
    let binned = Wall::new(rows, cols, points, Normals::PerPixel(normals))?.with_gain(gain)?;
    Ok((binned, y))
}

/// The cost above which a model with `p` parameters cannot beat the best criterion in `table`
/// (infinity while the table is empty).
fn give_up_cost(table: &[Vec<Option<Scored>>], noise: NoiseModel, n: f64, p: usize) -> f64 {
    give_up_cost_with(table, noise, n, p, 0.0)
}

/// [`give_up_cost`] for a model whose criterion adds `extra` to BIC's (a learned room's prior
/// over its edges, [`room_choice_penalty`]).
fn give_up_cost_with(
    table: &[Vec<Option<Scored>>],
    noise: NoiseModel,
    n: f64,
    p: usize,
    extra: f64,
) -> f64 {
    let best = best_criterion(table) - extra;
    match noise {
        NoiseModel::Poisson => 0.5 * (best - p as f64 * n.ln()),
        // N ln(RSS/N) + p ln N < best  <=>  RSS < N exp((best - p ln N)/N); cost = RSS/2.
        NoiseModel::Gaussian => 0.5 * n * ((best - p as f64 * n.ln()) / n).exp(),
    }
}

/// The best criterion in the table so far.
fn best_criterion(table: &[Vec<Option<Scored>>]) -> f64 {
    table
        .iter()
        .flatten()
        .flatten()
        .map(|s| s.criterion)
        .fold(f64::INFINITY, f64::min)
}

fn best_of(row: &[Option<Scored>]) -> Option<Scored> {
    row.iter()
        .flatten()
        .min_by(|a, b| a.criterion.total_cmp(&b.criterion))
        .cloned()
}

/// Per-tag estimates with Fisher uncertainties, resolution figures and confidence flags.
fn tag_estimates(
    wall: &Wall,
    image: &[f64],
    model: &TagModel,
    fit: &Fit,
    options: &LocalizeOptions,
) -> Result<Vec<TagEstimate>, LocalizeError> {
    let np = model.n_params();
    let n = model.n_pixels();
    let sigma2 = (2.0 * fit.cost / (n.saturating_sub(np).max(1)) as f64).max(f64::MIN_POSITIVE);
    // The split probe linearises the model at the fit; its Fisher information is
    // `fisher_information`'s.
    let probe = SplitProbe::new(wall, model, &fit.theta, sigma2, options)?;
    let cov = inverse_spd(probe.fisher(), np);
    let positions = model.positions(&fit.theta);
    let intensities = model.intensities(&fit.theta);
    let vol = options.volume;
    let size = [
        vol.max[0] - vol.min[0],
        vol.max[1] - vol.min[1],
        vol.max[2] - vol.min[2],
    ];
    let b0 = 3 * model.k();
    let dof = n.saturating_sub(np).max(1) as f64;
    let poor_fit =
        options.noise == NoiseModel::Poisson && 2.0 * fit.cost > dof + 5.0 * (2.0 * dof).sqrt();
    let residual: Vec<f64> = image.iter().zip(&fit.mu).map(|(y, m)| y - m).collect();
    let resolutions = options
        .resolution
        .then(|| {
            resolutions(
                wall,
                model,
                &fit.theta,
                &probe,
                sigma2,
                options,
                Some(&residual),
            )
        })
        .transpose()?;
    Ok((0..model.k())
        .map(|j| {
            let o = positions[j];
            let mut issues = Vec::new();
            if !fit.converged {
                issues.push(ConfidenceIssue::NotConverged);
            }
            if poor_fit {
                issues.push(ConfidenceIssue::PoorFit);
            }
            let tol = 1e-9;
            if (0..3).any(|a| {
                (o[a] - vol.min[a]).abs() <= tol * size[a].max(1.0)
                    || (o[a] - vol.max[a]).abs() <= tol * size[a].max(1.0)
            }) {
                issues.push(ConfidenceIssue::AtVolumeBound);
            }
            // Gradient of J_j with respect to theta, to propagate the covariance.
            let mut grad = vec![0.0; np];
            match model.brightness() {
                Brightness::Free => grad[b0 + j] = 1.0,
                Brightness::LaserSpot { position, normal } => {
                    let eta = fit.theta[b0];
                    let (h, gh) = kernel_grad(o, position, normal);
                    grad[b0] = h;
                    for a in 0..3 {
                        grad[3 * j + a] = eta * gh[a];
                    }
                }
            }
            let stats = cov.as_ref().and_then(|c| {
                let s: Vec<f64> = (0..3)
                    .map(|a| c[(3 * j + a) * np + 3 * j + a].sqrt())
                    .collect();
                let mut var_j = 0.0;
                for a in 0..np {
                    for b in 0..np {
                        var_j += grad[a] * c[a * np + b] * grad[b];
                    }
                }
                let out = ([s[0], s[1], s[2]], var_j.max(0.0).sqrt());
                (out.0.iter().all(|v| v.is_finite()) && out.1.is_finite()).then_some(out)
            });
            let (sigma, intensity_sigma) = match stats {
                Some(s) => s,
                None => {
                    issues.push(ConfidenceIssue::FisherSingular);
                    (size, intensities[j].abs().max(f64::MIN_POSITIVE))
                }
            };
            let clearance = wall.clearance(o);
            if norm(sigma) > options.max_relative_sigma * clearance.max(0.0) {
                issues.push(ConfidenceIssue::LargeUncertainty);
            }
            if intensities[j].is_nan()
                || intensities[j] < options.min_intensity_snr * intensity_sigma
            {
                issues.push(ConfidenceIssue::WeakIntensity);
            }
            let resolution = resolutions.as_ref().map_or(
                Resolution {
                    within: None,
                    direction: None,
                    merge_z: None,
                },
                |r| r[j],
            );
            if resolution.merge_z.is_some_and(|z| z > Z_MERGED) {
                issues.push(ConfidenceIssue::PossiblyMerged);
            }
            issues.dedup();
            TagEstimate {
                position: o,
                intensity: intensities[j],
                sigma,
                intensity_sigma,
                clearance,
                unresolved_within: resolution.within,
                unresolved_direction: resolution.direction,
                merge_z: resolution.merge_z,
                low_confidence: !issues.is_empty(),
                issues,
            }
        })
        .collect())
}

/// Carries positions and brightness over to a model with another background; background
/// coefficients shared by both bases are kept, new ones start at zero.
fn convert_background(from: &TagModel, theta: &[f64], to: &TagModel) -> Vec<f64> {
    let mut out = vec![0.0; to.n_params()];
    let n0 = from.background_offset();
    out[..n0].copy_from_slice(&theta[..n0]);
    let shared = from.background().n_terms().min(to.background().n_terms());
    let b_from = from.background_coefficients(theta);
    out[n0..n0 + shared].copy_from_slice(&b_from[..shared]);
    out
}

/// The pieces of a model whose tag positions are held: it is then bilinear in the brightness
/// parameters `beta` and the albedos `a`, `mu = sum_i beta_i (U_i + sum_r a_r V_ir) + sum_t
/// c_t B_t`, the pieces the model's own evaluation computes ([`TagModel::pieces`], one
/// evaluation's work), so they are its terms exactly up to rounding. The room search's screens
/// solve for `beta`, `a` and `c` by turns on these.
struct LinearImages {
    n: usize,
    /// First brightness, albedo and background index in the parameter vector.
    b0: usize,
    a0: usize,
    g0: usize,
    /// `U_i`, `n_brightness x P`.
    direct: Vec<f64>,
    /// `V_ir` at `(i * n_reflectors + r) * P`.
    relayed: Vec<f64>,
    /// `B_t`, `n_background x P`.
    basis: Vec<f64>,
}

impl LinearImages {
    /// The pieces of `model` at the tag positions of `theta`.
    fn new(model: &TagModel, theta: &[f64]) -> Self {
        let n = model.n_pixels();
        let k = model.k();
        let b0 = 3 * k;
        let a0 = b0 + model.n_brightness();
        let nr = model.n_reflectors();
        let g0 = model.background_offset();
        let pieces = model.pieces(theta);
        // Per brightness parameter: a tag's own (free intensities), or every tag's through its
        // excitation by the laser spot (one efficiency).
        let weights: Vec<Vec<f64>> = match model.brightness() {
            Brightness::Free => (0..k)
                .map(|j| (0..k).map(|i| f64::from(u8::from(i == j))).collect())
                .collect(),
            Brightness::LaserSpot { position, normal } => vec![model
                .positions(theta)
                .iter()
                .map(|o| kernel(*o, position, normal))
                .collect()],
        };
        let combine = |images: &[f64], w: &[f64]| {
            let mut out = vec![0.0; n];
            for (j, &c) in w.iter().enumerate().filter(|(_, c)| **c != 0.0) {
                out.iter_mut()
                    .zip(&images[j * n..(j + 1) * n])
                    .for_each(|(o, v)| *o += c * v);
            }
            out
        };
        let mut direct = Vec::with_capacity(weights.len() * n);
        let mut relayed = Vec::with_capacity(weights.len() * nr * n);
        for w in &weights {
            direct.extend(combine(&pieces.direct, w));
            for r in 0..nr {
                relayed.extend(combine(&pieces.relayed[r * k * n..(r + 1) * k * n], w));
            }
        }
        Self {
            n,
            b0,
            a0,
            g0,
            direct,
            relayed,
            basis: model.background_basis().to_vec(),
        }
    }

    fn n_reflectors(&self) -> usize {
        self.g0 - self.a0
    }

    /// `sum_r a_r V_ir + U_i`: the image per unit of brightness parameter `i`.
    fn per_brightness(&self, theta: &[f64], i: usize, out: &mut [f64]) {
        let (n, nr) = (self.n, self.n_reflectors());
        out.copy_from_slice(&self.direct[i * n..(i + 1) * n]);
        for r in 0..nr {
            let v = &self.relayed[(i * nr + r) * n..(i * nr + r + 1) * n];
            out.iter_mut()
                .zip(v)
                .for_each(|(o, v)| *o += theta[self.a0 + r] * v);
        }
    }

    /// The mean image at `theta` (its positions those the pieces were made at).
    fn mean(&self, theta: &[f64]) -> Vec<f64> {
        let n = self.n;
        let mut mu = vec![0.0; n];
        let mut col = vec![0.0; n];
        for i in 0..self.a0 - self.b0 {
            self.per_brightness(theta, i, &mut col);
            mu.iter_mut()
                .zip(&col)
                .for_each(|(m, c)| *m += theta[self.b0 + i] * c);
        }
        for (t, b) in self.basis.chunks_exact(n).enumerate() {
            mu.iter_mut()
                .zip(b)
                .for_each(|(m, b)| *m += theta[self.g0 + t] * b);
        }
        mu
    }

    /// The image with the parameters `group` at zero and its change per unit of each of them
    /// (`group.len() x P`), for a group on which the image is affine: background terms with
    /// either brightness or albedo parameters, not both.
    fn columns(&self, theta: &[f64], group: &[usize]) -> (Vec<f64>, Vec<f64>) {
        let n = self.n;
        let nr = self.n_reflectors();
        debug_assert!(
            !(group.iter().any(|g| (self.b0..self.a0).contains(g))
                && group.iter().any(|g| (self.a0..self.g0).contains(g))),
            "brightness and albedos together are not affine"
        );
        let mut zero = theta.to_vec();
        group.iter().for_each(|&g| zero[g] = 0.0);
        let base = self.mean(&zero);
        let mut cols = vec![0.0; group.len() * n];
        for (c, &g) in group.iter().enumerate() {
            let col = &mut cols[c * n..(c + 1) * n];
            if g < self.a0 {
                self.per_brightness(&zero, g - self.b0, col);
            } else if g < self.g0 {
                let r = g - self.a0;
                for i in 0..self.a0 - self.b0 {
                    let v = &self.relayed[(i * nr + r) * n..(i * nr + r + 1) * n];
                    col.iter_mut()
                        .zip(v)
                        .for_each(|(o, v)| *o += zero[self.b0 + i] * v);
                }
            } else {
                col.copy_from_slice(&self.basis[(g - self.g0) * n..(g - self.g0 + 1) * n]);
            }
        }
        (base, cols)
    }
}

/// State shared by all fits of one image: the data, bounds and seeding helpers.
struct Search<'a> {
    wall: &'a Wall,
    y: &'a [f64],
    options: &'a LocalizeOptions,
    rng: SplitMix,
    fits: usize,
    iterations: usize,
    /// Default depth when the width of a spot cannot be read.
    default_depth: f64,
    /// The room search's planes built so far (side, offset bits): a line search revisits them.
    planes: std::cell::RefCell<std::collections::HashMap<(RoomSide, u64), ReflectorTerms>>,
}

impl<'a> Search<'a> {
    fn new(
        wall: &'a Wall,
        y: &'a [f64],
        options: &'a LocalizeOptions,
    ) -> Result<Self, LocalizeError> {
        let c = options.volume.centre();
        Ok(Self {
            wall,
            y,
            options,
            rng: SplitMix::new(options.seed ^ 0x5EED_0F7A_6500),
            fits: 0,
            iterations: 0,
            default_depth: wall.clearance(c).max(1e-3),
            planes: Default::default(),
        })
    }

    fn settings(
        &self,
        max_iterations: usize,
        give_up: f64,
        same_basin: Option<SameBasin>,
    ) -> LmSettings {
        match self.options.noise {
            // Poisson costs are log-likelihoods: 1e-4 is far below what BIC (ln N per
            // parameter) or the statistical error (a cost change of 1/2 per sigma) resolve.
            NoiseModel::Poisson => LmSettings {
                max_iterations,
                abs_tol: 1e-4,
                rel_tol: 1e-13,
                window: 8,
                window_tol: 0.05,
                window_rel: 0.0,
                give_up,
                same_basin,
            },
            NoiseModel::Gaussian => LmSettings {
                max_iterations,
                abs_tol: 0.0,
                rel_tol: 1e-10,
                window: 8,
                window_tol: 0.0,
                window_rel: 1e-7,
                give_up,
                same_basin,
            },
        }
    }

    fn bounds(&self, model: &TagModel) -> (Vec<f64>, Vec<f64>) {
        let np = model.n_params();
        let mut lo = vec![f64::NEG_INFINITY; np];
        let mut hi = vec![f64::INFINITY; np];
        for j in 0..model.k() {
            for a in 0..3 {
                lo[3 * j + a] = self.options.volume.min[a];
                hi[3 * j + a] = self.options.volume.max[a];
            }
        }
        for b in 0..model.n_brightness() {
            lo[3 * model.k() + b] = 0.0;
        }
        if let Some(f) = model.floor_offset() {
            lo[f..f + model.n_reflectors()].fill(0.0);
        }
        (lo, hi)
    }

    fn run(
        &mut self,
        model: &TagModel,
        theta0: &[f64],
        max_iterations: usize,
        give_up: f64,
    ) -> Fit {
        self.run_unless_seen(model, theta0, max_iterations, give_up, None)
    }

    /// [`run`](Self::run), stopping early once the fit falls into the basin of `seen` (an
    /// earlier start's minimum for the same model).
    fn run_unless_seen(
        &mut self,
        model: &TagModel,
        theta0: &[f64],
        max_iterations: usize,
        give_up: f64,
        seen: Option<&Fit>,
    ) -> Fit {
        let same_basin = seen.map(|f| SameBasin {
            positions: f.theta[..3 * model.k()].to_vec(),
            cost: f.cost,
            // Half a unit of log-likelihood is one standard deviation of a single parameter;
            // for least squares the same in units of the residual variance.
            cost_tol: match self.options.noise {
                NoiseModel::Poisson => 0.5,
                NoiseModel::Gaussian => f.cost / self.y.len().max(1) as f64,
            },
        });
        let (lo, hi) = self.bounds(model);
        let fit = lm::fit(
            model,
            self.y,
            self.options.noise,
            theta0,
            &lo,
            &hi,
            self.settings(max_iterations, give_up, same_basin),
        );
        self.fits += 1;
        self.iterations += fit.iterations;
        fit
    }

    /// Starting parameter vectors for K tags in `model`: the K-1 solution plus a tag at the
    /// residual peak (so the K fit is never worse than the K-1 fit), the same with positions
    /// only, the K brightest image peaks, and random starts.
    fn starts(&mut self, k: usize, prev: Option<&Scored>, model: &TagModel) -> Vec<Vec<f64>> {
        let (rows, cols) = (self.wall.rows(), self.wall.cols());
        let vol = self.options.volume;
        let mut starts: Vec<Vec<f64>> = Vec::new();
        let smooth = smooth3(self.y, rows, cols);
        let base = smooth.iter().copied().fold(f64::INFINITY, f64::min);
        let peaks = local_maxima(&smooth, rows, cols, k.max(3));
        let prev_positions = prev.map(|p| p.model.positions(&p.fit.theta));
        match prev {
            None => {
                if let Some(&p) = peaks.first() {
                    let h = self.depth_from_width(&smooth, p, base);
                    for f in [1.0, 0.5, 2.0] {
                        starts.push(self.linear_init(model, &[self.seed_point(p, h * f)]));
                    }
                }
                for &p in peaks.iter().skip(1).take(1) {
                    let h = self.depth_from_width(&smooth, p, base);
                    starts.push(self.linear_init(model, &[self.seed_point(p, h)]));
                }
            }
            Some(prev) => {
                let positions = prev_positions.clone().unwrap_or_default();
                let resid: Vec<f64> = self
                    .y
                    .iter()
                    .zip(&prev.fit.mu)
                    .map(|(y, m)| y - m)
                    .collect();
                let rs = smooth3(&resid, rows, cols);
                for (i, &p) in local_maxima(&rs, rows, cols, 2).iter().enumerate() {
                    let h = self.depth_from_width(&rs, p, 0.0);
                    let o = self.seed_point(p, h);
                    if i == 0 {
                        starts.push(self.extend(prev, model, o, rs[p].max(0.0), p));
                    }
                    let mut s = positions.clone();
                    s.push(o);
                    starts.push(self.linear_init(model, &s));
                }
                if peaks.len() >= k {
                    let s: Vec<Vec3> = peaks[..k]
                        .iter()
                        .map(|&p| {
                            let h = self.depth_from_width(&smooth, p, base);
                            self.seed_point(p, h)
                        })
                        .collect();
                    starts.push(self.linear_init(model, &s));
                }
            }
        }
        for _ in 0..self.options.random_starts {
            let mut s: Vec<Vec3> = prev_positions.clone().unwrap_or_default();
            while s.len() < k {
                let mut o = [0.0; 3];
                for a in 0..3 {
                    o[a] = vol.min[a] + (vol.max[a] - vol.min[a]) * self.rng.next_f64();
                }
                s.push(o);
            }
            starts.push(self.linear_init(model, &s));
        }
        starts
    }

    /// The K-1 solution `prev` with one more tag at `o`, bright enough to explain a residual
    /// peak of `peak` counts at pixel `p`; parameters in the layout of `model`.
    fn extend(&self, prev: &Scored, model: &TagModel, o: Vec3, peak: f64, p: usize) -> Vec<f64> {
        let pm = &prev.model;
        let pt = &prev.fit.theta;
        let k = model.k();
        let mut theta = vec![0.0; model.n_params()];
        theta[..3 * (k - 1)].copy_from_slice(&pt[..3 * (k - 1)]);
        theta[3 * (k - 1)..3 * k].copy_from_slice(&o);
        let unit = TagModel::new(self.wall, 1, Background::None, Brightness::Free, 1)
            .map(|m| {
                let mut mu = vec![0.0; self.y.len()];
                m.evaluate(&[o[0], o[1], o[2], 1.0], &mut mu);
                mu[p]
            })
            .unwrap_or(0.0);
        let amp = if unit > 0.0 { peak / unit } else { 0.0 };
        match model.brightness() {
            Brightness::Free => {
                theta[3 * k..4 * k - 1].copy_from_slice(&pt[3 * (k - 1)..4 * (k - 1)]);
                theta[4 * k - 1] = amp;
            }
            Brightness::LaserSpot { .. } => theta[3 * k] = pt[3 * (k - 1)],
        }
        let shared = pm.background().n_terms().min(model.background().n_terms());
        let off = model.background_offset();
        theta[off..off + shared].copy_from_slice(&pm.background_coefficients(pt)[..shared]);
        theta
    }

    /// Replaces the background coefficients of `theta` by the least-squares fit of the basis
    /// to the image minus the tags' light; for counts, lifts the constant term if the model
    /// would go non-positive somewhere.
    fn refit_background(&self, model: &TagModel, theta: &[f64]) -> Vec<f64> {
        let nb = model.background().n_terms();
        let mut theta = theta.to_vec();
        if nb == 0 {
            return theta;
        }
        let off = model.background_offset();
        theta[off..].iter_mut().for_each(|v| *v = 0.0);
        let n = self.y.len();
        let mut mu = vec![0.0; n];
        model.evaluate(&theta, &mut mu);
        let basis = model
            .background()
            .basis_matrix(self.wall.rows(), self.wall.cols());
        let mut ata = vec![0.0; nb * nb];
        let mut atr = vec![0.0; nb];
        for p in 0..n {
            let row = &basis[p * nb..(p + 1) * nb];
            let r = self.y[p] - mu[p];
            for a in 0..nb {
                atr[a] += row[a] * r;
                for b in 0..nb {
                    ata[a * nb + b] += row[a] * row[b];
                }
            }
        }
        if let Some(c) = solve_spd(&ata, nb, &atr) {
            theta[off..].copy_from_slice(&c);
        }
        if self.options.noise == NoiseModel::Poisson {
            model.evaluate(&theta, &mut mu);
            let mean = self.y.iter().sum::<f64>() / n as f64;
            let floor = 1e-3 * mean.max(f64::MIN_POSITIVE);
            let min = mu.iter().copied().fold(f64::INFINITY, f64::min);
            if min < floor {
                // basis[0] is the constant term.
                theta[off] += floor - min;
            }
        }
        theta
    }

    /// The parameters of `from` in the layout of `model` (the same with further reflector terms
    /// after those `from` has), the new albedos at their weighted least-squares values (>= 0)
    /// against the residual of `from`.
    fn add_floor(&self, from: &Scored, model: &TagModel) -> Vec<f64> {
        let t = &from.fit.theta;
        let off = from.model.background_offset();
        let nr = model.n_reflectors() - from.model.n_reflectors();
        let mut theta = Vec::with_capacity(model.n_params());
        theta.extend_from_slice(&t[..off]);
        theta.extend(std::iter::repeat_n(0.0, nr));
        theta.extend_from_slice(&t[off..]);
        // Non-negative weighted least squares on the new albedos alone (the model is affine in
        // them with everything else held).
        let new: Vec<usize> = (off..off + nr).collect();
        self.solve_linear(model, &mut theta, &new, model.background_offset());
        theta
    }

    /// The room search's screen: `base` with reflector terms `terms` (its own first), its
    /// parameters `theta` in that layout, the tag positions held and the linear parameters
    /// refitted by weighted least squares (intensities and albedos >= 0). The second bounce is
    /// the product of an intensity and an albedo, so the two groups are solved by turns (each
    /// with the background), three times. With the positions held the model is bilinear in the
    /// two groups, so its pieces ([`LinearImages`]) are evaluated once and every solve works on
    /// their combinations. Returns the cost, the model and its parameters.
    fn screen(
        &self,
        base: &TagModel,
        terms: ReflectorTerms,
        theta: &[f64],
    ) -> Result<(f64, TagModel, Vec<f64>), LocalizeError> {
        let model = base.clone().with_terms(terms)?;
        let mut t = theta.to_vec();
        let images = LinearImages::new(&model, &t);
        let b0 = 3 * model.k();
        let a0 = b0 + model.n_brightness();
        let g0 = model.background_offset();
        let np = model.n_params();
        let albedos_and_background: Vec<usize> = (a0..np).collect();
        let brightness_and_background: Vec<usize> = (b0..a0).chain(g0..np).collect();
        for _ in 0..3 {
            let (zero, cols) = images.columns(&t, &albedos_and_background);
            self.solve_columns(&zero, &cols, &mut t, &albedos_and_background, g0);
            let (zero, cols) = images.columns(&t, &brightness_and_background);
            self.solve_columns(&zero, &cols, &mut t, &brightness_and_background, g0);
        }
        let mu = images.mean(&t);
        Ok((lm::cost(self.options.noise, self.y, &mu), model, t))
    }

    /// `base`'s reflector terms followed by learned planes beyond `sides` at `offsets`.
    fn learned_terms(
        &self,
        base: &TagModel,
        frame: &RoomFrame,
        sides: &[RoomSide],
        offsets: &[f64],
    ) -> Result<(ReflectorTerms, Vec<Reflector>), LocalizeError> {
        let planes: Vec<Reflector> = sides
            .iter()
            .zip(offsets)
            .map(|(s, o)| frame.plane(*s, *o, room::Cells::Fit))
            .collect();
        let mut built = Vec::with_capacity(planes.len());
        for ((side, offset), plane) in sides.iter().zip(offsets).zip(&planes) {
            let key = (*side, offset.to_bits());
            let cached = self.planes.borrow().get(&key).cloned();
            let terms = match cached {
                Some(t) => t,
                None => {
                    let t = ReflectorTerms::new(self.wall, std::slice::from_ref(plane))?;
                    let mut cache = self.planes.borrow_mut();
                    // Bounded: each plane holds pixels x cells transfer values.
                    if (cache.len() + 1) * self.wall.len() * plane.patches[0] * plane.patches[1]
                        > ROOM_CACHE_VALUES
                    {
                        cache.clear();
                    }
                    cache.insert(key, t.clone());
                    t
                }
            };
            built.push(terms);
        }
        let refs: Vec<&ReflectorTerms> = built.iter().collect();
        Ok((base.terms().concat(&refs)?, planes))
    }

    /// The offset of learned plane `j` (of `sides` at `offsets`) that screens best with the tag
    /// positions of `theta` held: the grid of [`room::OFFSETS_M`], then a parabolic line search
    /// between the best point's neighbours ([`room::parabolic_minimum`], to
    /// [`OFFSET_TOLERANCE_M`]). Returns it and its cost.
    ///
    /// With `warm` (a later round of the turns, `offsets[j]` the last round's offset, its plane
    /// cached) the search starts there instead: the points [`OFFSET_TOLERANCE_M`] on either side
    /// (two planes built), stepping downhill while the cost falls; the offset is settled when
    /// neither side is better, which is what a round after the last full fit usually finds (so
    /// the rounds' convergence check costs two planes, not a line search over the grid). The
    /// grid search runs when the steps leave the grid.
    #[allow(clippy::too_many_arguments)]
    fn refine_offset(
        &self,
        base: &TagModel,
        frame: &RoomFrame,
        sides: &[RoomSide],
        offsets: &[f64],
        j: usize,
        theta: &[f64],
        warm: bool,
    ) -> Result<(f64, f64), LocalizeError> {
        if warm {
            if let Some(found) = self.refine_offset_from(base, frame, sides, offsets, j, theta)? {
                return Ok(found);
            }
        }
        let mut failed = None;
        let mut trial = offsets.to_vec();
        let cost_at = |o: f64| {
            trial[j] = o;
            match self
                .learned_terms(base, frame, sides, &trial)
                .and_then(|(terms, _)| self.screen(base, terms, theta))
            {
                Ok((c, ..)) => c,
                Err(e) => {
                    failed = Some(e);
                    f64::INFINITY
                }
            }
        };
        let grid = &room::OFFSETS_M;
        let mut cost_at = cost_at;
        let costs: Vec<f64> = grid.iter().map(|&o| cost_at(o)).collect();
        let i = (0..grid.len())
            .min_by(|&a, &b| costs[a].total_cmp(&costs[b]))
            .unwrap_or(0);
        // The bracket: the best grid point's neighbours (half the first offset below the
        // grid; none above it: the grid's last offset is the widest room searched).
        let lo = match i {
            0 => (0.5 * grid[0], cost_at(0.5 * grid[0])),
            _ => (grid[i - 1], costs[i - 1]),
        };
        let Some(&above) = grid.get(i + 1) else {
            return match failed {
                Some(e) => Err(e),
                None => Ok((grid[i], costs[i])),
            };
        };
        let hi = (above, costs[i + 1]);
        let best = (grid[i], costs[i]);
        let (o, c) = if lo.1 < best.1 || hi.1 < best.1 {
            // The minimum is at a bracket's end: that end.
            if lo.1 < hi.1 {
                lo
            } else {
                hi
            }
        } else {
            room::parabolic_minimum(
                &mut cost_at,
                lo,
                best,
                hi,
                OFFSET_TOLERANCE_M,
                OFFSET_EVALUATIONS,
            )
        };
        match failed {
            Some(e) => Err(e),
            None => Ok((o, c)),
        }
    }

    /// [`refine_offset`](Self::refine_offset)'s warm start from `offsets[j]`; `None` when the
    /// downhill steps leave the grid (the grid search then decides).
    fn refine_offset_from(
        &self,
        base: &TagModel,
        frame: &RoomFrame,
        sides: &[RoomSide],
        offsets: &[f64],
        j: usize,
        theta: &[f64],
    ) -> Result<Option<(f64, f64)>, LocalizeError> {
        let grid = &room::OFFSETS_M;
        let (lowest, widest) = (0.5 * grid[0], grid[grid.len() - 1]);
        let mut trial = offsets.to_vec();
        let mut cost_at = |o: f64| -> Result<(f64, f64), LocalizeError> {
            trial[j] = o;
            let (terms, _) = self.learned_terms(base, frame, sides, &trial)?;
            Ok((o, self.screen(base, terms, theta)?.0))
        };
        let h = OFFSET_TOLERANCE_M;
        let here = offsets[j];
        if here - h < lowest || here + h > widest {
            return Ok(None);
        }
        let mid = cost_at(here)?;
        let (lo, hi) = (cost_at(here - h)?, cost_at(here + h)?);
        if mid.1 <= lo.1 && mid.1 <= hi.1 {
            return Ok(Some(mid));
        }
        // Downhill: steps growing by the golden ratio until the cost rises again, then the
        // parabolic search inside that bracket.
        let sign = if lo.1 < hi.1 { -1.0 } else { 1.0 };
        let (mut a, mut b) = (mid, if sign < 0.0 { lo } else { hi });
        let mut step = h;
        for _ in 0..OFFSET_EVALUATIONS {
            step *= 1.618_033_988_749_895;
            let x = b.0 + sign * step;
            if x < lowest || x > widest {
                return Ok(None);
            }
            let c = cost_at(x)?;
            if c.1 >= b.1 {
                let (l, r) = if sign < 0.0 { (c, a) } else { (a, c) };
                let mut failed = None;
                let found = room::parabolic_minimum(
                    |o| match cost_at(o) {
                        Ok((_, c)) => c,
                        Err(e) => {
                            failed = Some(e);
                            f64::INFINITY
                        }
                    },
                    l,
                    b,
                    r,
                    OFFSET_TOLERANCE_M,
                    OFFSET_EVALUATIONS,
                );
                return match failed {
                    Some(e) => Err(e),
                    None => Ok(Some(found)),
                };
            }
            (a, b) = (b, c);
        }
        Ok(None)
    }

    /// Sets the parameters `group` of `theta` (on which `model` is affine with the others held)
    /// to their weighted least-squares values (weights `1 / max(y, 1)` for Poisson counts),
    /// those below index `free_from` kept >= 0 by dropping the most negative and solving again.
    /// Leaves `theta` as it was when the normal equations are singular.
    fn solve_linear(&self, model: &TagModel, theta: &mut [f64], group: &[usize], free_from: usize) {
        let n = self.y.len();
        let mut zero = theta.to_vec();
        group.iter().for_each(|&g| zero[g] = 0.0);
        let mut base = vec![0.0; n];
        model.evaluate(&zero, &mut base);
        let mut cols = vec![0.0; group.len() * n];
        for (c, &g) in group.iter().enumerate() {
            let mut unit = zero.clone();
            unit[g] = 1.0;
            let col = &mut cols[c * n..(c + 1) * n];
            model.evaluate(&unit, col);
            col.iter_mut().zip(&base).for_each(|(v, b)| *v -= b);
        }
        self.solve_columns(&base, &cols, theta, group, free_from);
    }

    /// [`solve_linear`](Self::solve_linear) on the model's value `base` with `group` at zero
    /// and its columns `cols` (`group.len() x P`, the image's change per unit of each).
    fn solve_columns(
        &self,
        base: &[f64],
        cols: &[f64],
        theta: &mut [f64],
        group: &[usize],
        free_from: usize,
    ) {
        let n = self.y.len();
        let w: Vec<f64> = (0..n)
            .map(|p| match self.options.noise {
                NoiseModel::Poisson => 1.0 / self.y[p].max(1.0),
                NoiseModel::Gaussian => 1.0,
            })
            .collect();
        let r: Vec<f64> = (0..n).map(|p| self.y[p] - base[p]).collect();
        let mut active: Vec<usize> = (0..group.len()).collect();
        while !active.is_empty() {
            let na = active.len();
            let mut ata = vec![0.0; na * na];
            let mut atr = vec![0.0; na];
            for (a, &ca) in active.iter().enumerate() {
                let xa = &cols[ca * n..(ca + 1) * n];
                atr[a] = (0..n).map(|p| w[p] * xa[p] * r[p]).sum();
                for (b, &cb) in active.iter().enumerate().skip(a) {
                    let xb = &cols[cb * n..(cb + 1) * n];
                    let v: f64 = (0..n).map(|p| w[p] * xa[p] * xb[p]).sum();
                    ata[a * na + b] = v;
                    ata[b * na + a] = v;
                }
            }
            let Some(x) = solve_spd(&ata, na, &atr) else {
                return;
            };
            let worst = (0..na)
                .filter(|&a| group[active[a]] < free_from && x[a] < 0.0)
                .min_by(|&a, &b| x[a].total_cmp(&x[b]));
            match worst {
                Some(a) => {
                    active.remove(a);
                }
                None => {
                    group.iter().for_each(|&g| theta[g] = 0.0);
                    for (a, &c) in active.iter().enumerate() {
                        theta[group[c]] = x[a];
                    }
                    return;
                }
            }
        }
    }

    /// The room search from `from` (module `room`): every free edge at every grid offset is
    /// screened alone with the tag positions held (the precomputed coarse planes of `grid`),
    /// then every pair of free edges at every pair of grid offsets. For the best single plane and the
    /// best pair the offsets (a line search each, positions held) and everything else (a full
    /// fit) are fitted by turns until no offset moves by a millimetre ([`ROOM_ROUNDS`] at
    /// most); from the single plane's fit a second plane is searched the same way. Returns the
    /// fits that improve `from`'s criterion.
    fn learn_room(
        &mut self,
        from: &Scored,
        frame: &RoomFrame,
        grid: &[Vec<ReflectorTerms>],
        max: usize,
        table: &[Vec<Option<Scored>>],
    ) -> Result<Vec<Scored>, LocalizeError> {
        let n = self.y.len();
        let base = &from.model;
        // `from`'s parameters with `m` new albedos (0) after its own.
        let with_albedos = |m: usize| {
            let mut t = from.fit.theta.clone();
            let at = base.background_offset();
            t.splice(at..at, std::iter::repeat_n(0.0, m));
            t
        };
        let sides = RoomSide::ALL;
        let offsets = &room::OFFSETS_M;
        // Screens: every free edge at every grid offset alone; then every pair of free edges,
        // at every pair of offsets. (cost, [(side, offset index)]).
        let theta1 = with_albedos(1);
        let used = |s: usize| from.learned.iter().any(|l| l.side == sides[s]);
        let mut per_side: Vec<(f64, usize, usize)> = Vec::new();
        for s1 in (0..sides.len()).filter(|&s| !used(s)) {
            let mut best: Option<(f64, usize, usize)> = None;
            for o1 in 0..offsets.len() {
                let terms = base.terms().concat(&[&grid[s1][o1]])?;
                let (cost, ..) = self.screen(base, terms, &theta1)?;
                if best.is_none_or(|(c, ..)| cost < c) {
                    best = Some((cost, s1, o1));
                }
            }
            per_side.extend(best);
        }
        let mut candidates: Vec<(f64, Vec<(usize, usize)>)> = Vec::new();
        if let Some(&(c, s1, o1)) = per_side.iter().min_by(|a, b| a.0.total_cmp(&b.0)) {
            candidates.push((c, vec![(s1, o1)]));
        }
        if max >= 2 {
            let theta2 = with_albedos(2);
            // Every pair of free edges at every pair of grid offsets: a single plane's best
            // offset is bent by the light of a second one, so the pair is screened on its own
            // grid (the screens are cheap: cached coarse planes, linear solves).
            let mut pair: Option<(f64, Vec<(usize, usize)>)> = None;
            for (i, &(_, s1, _)) in per_side.iter().enumerate() {
                for &(_, s2, _) in &per_side[i + 1..] {
                    for o1 in 0..offsets.len() {
                        for o2 in 0..offsets.len() {
                            let terms = base.terms().concat(&[&grid[s1][o1], &grid[s2][o2]])?;
                            let (cost, ..) = self.screen(base, terms, &theta2)?;
                            if pair.as_ref().is_none_or(|(c, _)| cost < *c) {
                                pair = Some((cost, vec![(s1, o1), (s2, o2)]));
                            }
                        }
                    }
                }
            }
            candidates.extend(pair);
        }
        let mut out = Vec::new();
        for (screened, chosen) in candidates {
            // The full fit is tried when holding the tag positions already gains something
            // (`ROOM_SCREEN_GAIN` per plane); the criterion judges what it then reaches.
            if 2.0 * (from.fit.cost - screened) < ROOM_SCREEN_GAIN * chosen.len() as f64 {
                continue;
            }
            let these: Vec<RoomSide> = chosen.iter().map(|&(s, _)| sides[s]).collect();
            let mut at: Vec<f64> = chosen.iter().map(|&(_, o)| offsets[o]).collect();
            let mut theta = with_albedos(chosen.len());
            let mut fitted: Option<Scored> = None;
            'rounds: for round in 0..ROOM_ROUNDS {
                let before = at.clone();
                for j in 0..these.len() {
                    at[j] = self
                        .refine_offset(base, frame, &these, &at, j, &theta, round > 0)?
                        .0;
                    // A plane whose best offset is the widest searched is not located: its
                    // light is a smooth field that a background can be as well, not a wall.
                    if at[j] >= room::OFFSETS_M[room::OFFSETS_M.len() - 1] {
                        fitted = None;
                        break 'rounds;
                    }
                }
                // Converged: no offset moved by a millimetre since the last full fit.
                if round > 0 && before.iter().zip(&at).all(|(a, b)| (a - b).abs() < 1e-3) {
                    break;
                }
                let (terms, planes) = self.learned_terms(base, frame, &these, &at)?;
                let (_, model, theta0) = self.screen(base, terms, &theta)?;
                let mut learned = from.learned.clone();
                learned.extend(these.iter().zip(&at).zip(planes).map(
                    |((side, offset), reflector)| LearnedReflector {
                        side: *side,
                        offset_m: *offset,
                        reflector,
                        albedo: 0.0,
                    },
                ));
                let p = model.n_params() + learned.len();
                let extra = room_choice_penalty(learned.len());
                let give_up = give_up_cost_with(table, self.options.noise, n as f64, p, extra);
                let fit = self.run(&model, &theta0, self.options.max_iterations, give_up);
                let Some(next) = Scored::with_learned(model, fit, self.options.noise, n, learned)
                else {
                    break;
                };
                theta = next.fit.theta.clone();
                if fitted.as_ref().is_none_or(|f| next.criterion < f.criterion) {
                    fitted = Some(next);
                }
            }
            if let Some(next) = fitted.filter(|f| f.criterion < from.criterion) {
                // From a single plane's fit, a second one by the same search (its positions no
                // longer carry that plane's light).
                if chosen.len() == 1 && max >= 2 {
                    out.extend(self.learn_room(&next, frame, grid, max - 1, table)?);
                }
                out.push(next);
            }
        }
        Ok(out)
    }

    /// The parameters of `from` without the tag whose removal raises the cost least.
    fn best_drop(&self, from: &Scored) -> Option<Vec<f64>> {
        let m = &from.model;
        let k = m.k();
        let mut reduced =
            TagModel::new(self.wall, k - 1, m.background(), m.brightness(), 1).ok()?;
        if m.has_floor() {
            reduced = reduced.with_terms(m.terms().clone()).ok()?;
        }
        let mut mu = vec![0.0; self.y.len()];
        let mut best: Option<(f64, Vec<f64>)> = None;
        for drop in 0..k {
            let t = &from.fit.theta;
            let mut theta = Vec::with_capacity(reduced.n_params());
            for j in (0..k).filter(|j| *j != drop) {
                theta.extend_from_slice(&t[3 * j..3 * j + 3]);
            }
            match m.brightness() {
                Brightness::Free => {
                    theta.extend((0..k).filter(|j| *j != drop).map(|j| t[3 * k + j]));
                }
                Brightness::LaserSpot { .. } => theta.push(t[3 * k]),
            }
            theta.extend_from_slice(m.albedos(t));
            theta.extend_from_slice(m.background_coefficients(t));
            reduced.evaluate(&theta, &mut mu);
            let c = lm::cost(self.options.noise, self.y, &mu);
            if c.is_finite() && best.as_ref().is_none_or(|b| c < b.0) {
                best = Some((c, theta));
            }
        }
        best.map(|b| b.1)
    }

    /// The point `h` in front of the wall point of pixel `p`, clamped into the hidden volume.
    fn seed_point(&self, p: usize, h: f64) -> Vec3 {
        let d = self.wall.points()[p];
        let n = self.wall.normals()[p];
        self.options
            .volume
            .clamp([d[0] + h * n[0], d[1] + h * n[1], d[2] + h * n[2]])
    }

    /// Depth from the half-width of the spot around pixel `p`: for `h/(rho^2 + h^2)^(3/2)` the
    /// half maximum is at `rho = h sqrt(2^(2/3) - 1) = 0.7664 h`
    /// (docs/physics-references.md D.1 item 1).
    fn depth_from_width(&self, img: &[f64], p: usize, base: f64) -> f64 {
        let (rows, cols) = (self.wall.rows() as isize, self.wall.cols() as isize);
        let (r0, c0) = ((p as isize) / cols, (p as isize) % cols);
        let peak = img[p] - base;
        if peak.is_nan() || peak <= 0.0 {
            return self.default_depth;
        }
        let half = base + 0.5 * peak;
        let (du, dv) = self.wall.footprint(p);
        let mut radii = Vec::new();
        for (dr, dc, step) in [
            (0, 1, norm(du)),
            (0, -1, norm(du)),
            (1, 0, norm(dv)),
            (-1, 0, norm(dv)),
        ] {
            let mut prev_v = img[p];
            let (mut r, mut c) = (r0, c0);
            for i in 1.. {
                r += dr;
                c += dc;
                if r < 0 || c < 0 || r >= rows || c >= cols {
                    break;
                }
                let v = img[(r * cols + c) as usize];
                if v <= half {
                    let frac = if prev_v > v {
                        (prev_v - half) / (prev_v - v)
                    } else {
                        1.0
                    };
                    radii.push((i as f64 - 1.0 + frac) * step);
                    break;
                }
                prev_v = v;
            }
        }
        if radii.is_empty() {
            // The spot is wider than the image: the tag is far.
            return 2.0 * self.default_depth;
        }
        let rho = radii.iter().sum::<f64>() / radii.len() as f64;
        let h = rho / (2f64.powf(2.0 / 3.0) - 1.0).sqrt();
        h.max(1e-3)
    }

    /// Parameters for given positions: brightness and background by linear least squares,
    /// brightness clamped positive.
    fn linear_init(&self, model: &TagModel, positions: &[Vec3]) -> Vec<f64> {
        let np = model.n_params();
        let n = self.y.len();
        let nbr = model.n_brightness();
        let nb = model.background().n_terms();
        let nc = nbr + nb;
        let b0 = 3 * model.k();
        let mut theta = vec![0.0; np];
        for (j, o) in positions.iter().enumerate() {
            theta[3 * j..3 * j + 3].copy_from_slice(&self.options.volume.clamp(*o));
        }
        // Columns of the linear part: one model evaluation per unit coefficient.
        let mut cols = vec![0.0; nc * n];
        let mut unit = theta.clone();
        for c in 0..nc {
            unit[b0..].iter_mut().for_each(|v| *v = 0.0);
            unit[b0 + c] = 1.0;
            model.evaluate(&unit, &mut cols[c * n..(c + 1) * n]);
        }
        let mut ata = vec![0.0; nc * nc];
        let mut aty = vec![0.0; nc];
        for a in 0..nc {
            let ca = &cols[a * n..(a + 1) * n];
            aty[a] = ca.iter().zip(self.y).map(|(x, y)| x * y).sum();
            for b in a..nc {
                let v: f64 = ca
                    .iter()
                    .zip(&cols[b * n..(b + 1) * n])
                    .map(|(x, y)| x * y)
                    .sum();
                ata[a * nc + b] = v;
                ata[b * nc + a] = v;
            }
        }
        let ymax = self.y.iter().copied().fold(0.0, f64::max).max(1e-300);
        let coef = solve_spd(&ata, nc, &aty);
        for c in 0..nbr {
            let colmax = cols[c * n..(c + 1) * n]
                .iter()
                .copied()
                .fold(0.0, f64::max)
                .max(1e-300);
            let fallback = 0.5 * ymax / colmax;
            let v = coef.as_ref().map_or(fallback, |x| x[c]);
            theta[b0 + c] = if v > 1e-3 * fallback { v } else { fallback };
        }
        if let Some(x) = coef {
            theta[b0 + nbr..].copy_from_slice(&x[nbr..]);
        }
        theta
    }
}

/// 3x3 box mean (edges use the available neighbours).
fn smooth3(img: &[f64], rows: usize, cols: usize) -> Vec<f64> {
    let mut out = vec![0.0; img.len()];
    for r in 0..rows {
        for c in 0..cols {
            let mut s = 0.0;
            let mut n = 0.0;
            for rr in r.saturating_sub(1)..(r + 2).min(rows) {
                for cc in c.saturating_sub(1)..(c + 2).min(cols) {
                    s += img[rr * cols + cc];
                    n += 1.0;
                }
            }
            out[r * cols + c] = s / n;
        }
    }
    out
}

/// Up to `n` strict local maxima over the 3x3 neighbourhood, highest first.
fn local_maxima(img: &[f64], rows: usize, cols: usize, n: usize) -> Vec<usize> {
    let mut peaks: Vec<usize> = (0..rows * cols)
        .filter(|&p| {
            let (r, c) = (p / cols, p % cols);
            let v = img[p];
            let mut ok = true;
            for rr in r.saturating_sub(1)..(r + 2).min(rows) {
                for cc in c.saturating_sub(1)..(c + 2).min(cols) {
                    let q = rr * cols + cc;
                    if q != p && (img[q] > v || (img[q] == v && q < p)) {
                        ok = false;
                    }
                }
            }
            ok
        })
        .collect();
    peaks.sort_by(|&a, &b| img[b].total_cmp(&img[a]));
    peaks.truncate(n);
    peaks
}
