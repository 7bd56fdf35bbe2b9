//! `allphotons bench ...`: the command line of the bench studies. The studies themselves
//! (timings printed as figures, never asserted in tests; the accuracy studies that write
//! docs/bench; the Python reference runs) live in the `allphotons-studies` crate: this module
//! holds their clap structs, turns each into the study's plain options and calls it.

use std::path::PathBuf;

use allphotons_studies::{charts, ingest, localize, scatter, spad, speed, tags, throughput};
use clap::{Args, Subcommand};

/// What to time.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Through-scattering reconstruction.
    Recon(BenchReconArgs),
    /// Tag localization: one tag, and K selection up to 5, against the SciPy reference.
    Localize(BenchLocalizeArgs),
    /// Monte Carlo photon transport: scattering events/s per core and photons/s.
    Mc(BenchMcArgs),
    /// Acquisition engine ingest (frames/s, photons/s, zero drops) and live snapshot latency.
    Ingest(BenchIngestArgs),
    /// SPAD frame decoding + histogramming, timestamps per second on one core.
    Spad(BenchSpadArgs),
    /// Scattering study: error in mu_s', mu_a and the target against compute time (Pareto).
    ScatterPareto(ParetoArgs),
    /// Scattering study: accuracy against photon budget on Monte Carlo replay data.
    ScatterPhotons(PhotonsArgs),
    /// Scattering study: model choice (kernel, model, lateral, mu_a) on Monte Carlo data.
    ScatterModels(ModelsArgs),
    /// Tag study: parametric vs OMP vs NNLS against time, photons (with the CRB), spacing of
    /// two tags, K selection for 1-5 tags and floor clutter (`--only` picks parts).
    Tags(TagsArgs),
    /// All three scattering studies into one folder (docs/bench).
    AllScatter(AllArgs),
    /// One table of ingest, Monte Carlo, reconstruction and localization speed, each next to
    /// its reference measured in the same run.
    Throughput(ThroughputArgs),
    /// Every study (scattering, tags, throughput) into one folder (docs/bench).
    All(BenchAllArgs),
    /// Draws the accuracy studies' charts again from their CSVs in a folder (docs/bench),
    /// without running the studies: PNG and SVG for every study CSV found.
    Charts(ChartsArgs),
}

/// Arguments of `bench charts`.
#[derive(Debug, Args)]
pub struct ChartsArgs {
    /// Folder holding the study CSVs (pareto.csv, photons.csv, models.csv, tags_*.csv); the
    /// charts are written beside them.
    #[arg(long, default_value = "docs/bench")]
    pub dir: PathBuf,
}

/// Runs a `bench` subcommand.
pub fn run(command: BenchCommand) -> anyhow::Result<()> {
    match command {
        BenchCommand::Recon(a) => speed::recon(a.into()),
        BenchCommand::Localize(a) => localize::bench(a.into()),
        BenchCommand::Mc(a) => speed::mc(a.into()),
        BenchCommand::Ingest(a) => ingest::run(a.into()),
        BenchCommand::Spad(a) => spad::spad(a.into()),
        BenchCommand::ScatterPareto(a) => scatter::pareto(a.into()),
        BenchCommand::ScatterPhotons(a) => scatter::photons(a.into()),
        BenchCommand::ScatterModels(a) => scatter::models(a.into()),
        BenchCommand::Tags(a) => tags::tags(a.into()),
        BenchCommand::AllScatter(a) => scatter::all(a.into()),
        BenchCommand::Throughput(a) => throughput::throughput(a.into()),
        BenchCommand::All(a) => throughput::all(a.into()),
        BenchCommand::Charts(a) => {
            let written = charts::charts(&a.dir)?;
            println!(
                "drew {} charts (PNG and SVG) in {}",
                written.len(),
                a.dir.display()
            );
            Ok(())
        }
    }
}

/// Arguments of `bench mc`.
#[derive(Debug, Args)]
pub struct BenchMcArgs {
    /// Photons for the 2 x 8 mm slab on all cores (a quarter of them on one core).
    #[arg(long, default_value_t = 2_000_000)]
    pub photons: u64,
    /// Photons for the thesis geometry (30 mm, mu_s = 20/mm, g = 0.9) on all cores.
    #[arg(long, default_value_t = 20_000)]
    pub thesis_photons: u64,
    /// Worker threads for the all-core runs (0 = all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Python interpreter with `pmcxcl` (and an OpenCL CPU device) for the MCX-CL peer run on
    /// the same slab (env ALLPHOTONS_REF_PYTHON, else python3); without it the peer column says
    /// why it did not run.
    #[arg(long)]
    pub reference_python: Option<String>,
    /// The MCX-CL peer script.
    #[arg(long, default_value = "tools/reference/mcxcl_slab.py")]
    pub reference_script: PathBuf,
    /// Photons for the MCX-CL peer run.
    #[arg(long, default_value_t = 1_000_000)]
    pub reference_photons: u64,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `bench recon`.
#[derive(Debug, Args)]
pub struct BenchReconArgs {
    /// Work folder for the synthetic case and outputs.
    #[arg(long, default_value = "bench-out")]
    pub out: PathBuf,
    /// Repetitions per figure (the median is reported).
    #[arg(long, default_value_t = 3)]
    pub repeat: usize,
    /// Python interpreter with jax for the reference (env ALLPHOTONS_REF_PYTHON, else python3).
    #[arg(long)]
    pub reference_python: Option<String>,
    /// The JAX reference script (default: `api_jax.py` in `$ALLPHOTONS_REFERENCE_DIR`; not
    /// shipped, so without either the reference is not run).
    #[arg(long)]
    pub reference_script: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `bench ingest`.
#[derive(Debug, Args, Clone)]
pub struct BenchIngestArgs {
    /// Seconds per engine run.
    #[arg(long, default_value_t = 3.0)]
    pub seconds: f64,
    /// Work folder (run store of the benchmark's runs; removed afterwards).
    #[arg(long, default_value = "bench-out/ingest")]
    pub out: PathBuf,
    /// A PF32 library to measure the PF32 driver on (the simulated one:
    /// target/release/liballphotons_pf32_sim.so after `cargo build --release -p
    /// allphotons-pf32-sim`); without it that row is not measured.
    #[arg(long)]
    pub pf32_library: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `bench spad`.
#[derive(Debug, Args)]
pub struct BenchSpadArgs {
    /// Frames per pass.
    #[arg(long, default_value_t = 4096)]
    pub frames: usize,
    /// Fraction of pixels with a photon in each frame (0-1).
    #[arg(long, default_value_t = 1.0)]
    pub occupancy: f64,
    /// Passes per figure (the median is reported).
    #[arg(long, default_value_t = 5)]
    pub repeat: usize,
    /// Code distribution: `uniform` over 1-1023 (worst case for the cache) or `pulse` (a
    /// 20-code-wide Gaussian peak at code 600 with an exponential tail, like a TCSPC decay).
    #[arg(long, default_value = "pulse")]
    pub codes: String,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `bench scatter-pareto`.
#[derive(Debug, Args, Clone)]
pub struct ParetoArgs {
    /// Output folder (CSV, PNG, markdown; the synthetic case goes to `case/` inside it).
    #[arg(long)]
    pub out: PathBuf,
    /// Repetitions per timing (the median is reported).
    #[arg(long, default_value_t = 3)]
    pub repeat: usize,
    /// Photons of the synthetic case.
    #[arg(long, default_value_t = 1e7)]
    pub photons: f64,
    /// Pixels per side of the synthetic case.
    #[arg(long, default_value_t = 32)]
    pub pixels: usize,
    /// Time bins of the synthetic case.
    #[arg(long, default_value_t = 64)]
    pub bins: usize,
    /// Monte Carlo measurement folder (with mask.npy and a [truth] table).
    #[arg(long, default_value = "sim-devices/data/slab2x8-a")]
    pub mc_folder: PathBuf,
    /// Leave out the Monte Carlo folder.
    #[arg(long)]
    pub no_mc: bool,
    /// Only these methods (comma-separated names from the table; default all).
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
}

/// Arguments of `bench scatter-photons`.
#[derive(Debug, Args, Clone)]
pub struct PhotonsArgs {
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Monte Carlo replay data.
    #[arg(long, default_value = "sim-devices/data/slab2x8-a/photons.replay")]
    pub replay: PathBuf,
    /// Measurement folder whose scene.toml and mask.npy describe the replay data.
    #[arg(long, default_value = "sim-devices/data/slab2x8-a")]
    pub folder: PathBuf,
    /// Expected counts in the whole cube (comma-separated).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "1e7,3e6,1e6,3e5,1e5,3e4,1e4,5e3"
    )]
    pub budgets: Vec<f64>,
    /// Poisson draws per budget (seeds 1..=N).
    #[arg(long, default_value_t = 1)]
    pub draws: u64,
    /// Only these methods (comma-separated; default all).
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
}

/// Arguments of `bench scatter-models`.
#[derive(Debug, Args, Clone)]
pub struct ModelsArgs {
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Monte Carlo folder with the "A" mask.
    #[arg(long, default_value = "sim-devices/data/slab2x8-a")]
    pub mask_folder: PathBuf,
    /// Monte Carlo folder of the clear slab (no mask).
    #[arg(long, default_value = "sim-devices/data/slab2x8-clear")]
    pub clear_folder: PathBuf,
}

/// Arguments of `bench all-scatter`.
#[derive(Debug, Args, Clone)]
pub struct AllArgs {
    /// Output folder (docs/bench in the repository).
    #[arg(long, default_value = "docs/bench")]
    pub out: PathBuf,
    /// Repetitions per timing in the Pareto study.
    #[arg(long, default_value_t = 3)]
    pub repeat: usize,
}

/// Arguments of `bench tags`.
#[derive(Debug, Args, Clone)]
pub struct TagsArgs {
    /// Output folder (docs/bench in the repository).
    #[arg(long, default_value = "docs/bench")]
    pub out: PathBuf,
    /// Poisson draws per point (the photons part uses 4x as many).
    #[arg(long, default_value_t = 5)]
    pub draws: usize,
    /// Parts to run (default all): pareto, photons, spacing, order, clutter.
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
    /// The small, fast subset the CI regression test runs: fewer methods, budgets, spacings
    /// and scenes (a few seconds).
    #[arg(long)]
    pub ci: bool,
}

/// Arguments of `bench throughput`.
#[derive(Debug, Args, Clone)]
pub struct ThroughputArgs {
    /// Output folder (docs/bench in the repository): throughput.md, throughput.json.
    #[arg(long, default_value = "docs/bench")]
    pub out: PathBuf,
    /// Work folder for the cases (removed afterwards).
    #[arg(long, default_value = "bench-out/throughput")]
    pub work: PathBuf,
    /// Python with jax (recon reference) and scipy + scikit-learn (localization reference);
    /// env ALLPHOTONS_REF_PYTHON, else python3.
    #[arg(long)]
    pub reference_python: Option<String>,
    /// Folder of the Python references (`api_jax.py`, `localize_scipy.py`; not shipped); env
    /// ALLPHOTONS_REFERENCE_DIR.
    #[arg(long)]
    pub reference_dir: Option<PathBuf>,
    /// Seconds per ingest run.
    #[arg(long, default_value_t = 3.0)]
    pub ingest_seconds: f64,
    /// Monte Carlo photons (2 x 8 mm slab, all cores).
    #[arg(long, default_value_t = 1_000_000)]
    pub mc_photons: u64,
}

/// Arguments of `bench all`.
#[derive(Debug, Args, Clone)]
pub struct BenchAllArgs {
    /// Output folder (docs/bench in the repository).
    #[arg(long, default_value = "docs/bench")]
    pub out: PathBuf,
    /// Python for the references (see `bench throughput`).
    #[arg(long)]
    pub reference_python: Option<String>,
    /// Folder of the Python references (`api_jax.py`, `localize_scipy.py`; not shipped); env
    /// ALLPHOTONS_REFERENCE_DIR.
    #[arg(long)]
    pub reference_dir: Option<PathBuf>,
    /// Poisson draws per point of the tag study.
    #[arg(long, default_value_t = 5)]
    pub draws: usize,
}
/// Arguments of `bench localize`.
#[derive(Debug, Clone, Args)]
pub struct BenchLocalizeArgs {
    /// Work folder for the synthetic cases.
    #[arg(long, default_value = "bench-out/localize")]
    pub out: PathBuf,
    /// Repetitions per figure (the median is reported).
    #[arg(long, default_value_t = 5)]
    pub repeat: usize,
    /// Pixels per side of the benchmark images.
    #[arg(long, default_value_t = 64)]
    pub pixels: usize,
    /// Python interpreter for the SciPy reference (env ALLPHOTONS_REF_PYTHON, else python3).
    #[arg(long)]
    pub reference_python: Option<String>,
    /// The SciPy reference script (default: `localize_scipy.py` in
    /// `$ALLPHOTONS_REFERENCE_DIR`; not shipped, so without either the reference is not run).
    #[arg(long)]
    pub reference_script: Option<PathBuf>,
    /// Run only this case.
    #[arg(long, value_parser = ["one_tag", "one_tag_k_free", "k_up_to_5"])]
    pub case: Option<String>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

// The flags, as the studies' plain options (field for field).

impl From<BenchMcArgs> for speed::McOptions {
    fn from(a: BenchMcArgs) -> Self {
        speed::McOptions {
            photons: a.photons,
            thesis_photons: a.thesis_photons,
            threads: a.threads,
            reference_python: a.reference_python,
            reference_script: a.reference_script,
            reference_photons: a.reference_photons,
            json: a.json,
        }
    }
}

impl From<BenchReconArgs> for speed::ReconOptions {
    fn from(a: BenchReconArgs) -> Self {
        speed::ReconOptions {
            out: a.out,
            repeat: a.repeat,
            reference_python: a.reference_python,
            reference_script: a.reference_script,
            json: a.json,
        }
    }
}

impl From<BenchIngestArgs> for ingest::IngestOptions {
    fn from(a: BenchIngestArgs) -> Self {
        ingest::IngestOptions {
            seconds: a.seconds,
            out: a.out,
            pf32_library: a.pf32_library,
            json: a.json,
        }
    }
}

impl From<BenchSpadArgs> for spad::SpadOptions {
    fn from(a: BenchSpadArgs) -> Self {
        spad::SpadOptions {
            frames: a.frames,
            occupancy: a.occupancy,
            repeat: a.repeat,
            codes: a.codes,
            json: a.json,
        }
    }
}

impl From<ParetoArgs> for scatter::ParetoOptions {
    fn from(a: ParetoArgs) -> Self {
        scatter::ParetoOptions {
            out: a.out,
            repeat: a.repeat,
            photons: a.photons,
            pixels: a.pixels,
            bins: a.bins,
            mc_folder: a.mc_folder,
            no_mc: a.no_mc,
            only: a.only,
        }
    }
}

impl From<PhotonsArgs> for scatter::PhotonsOptions {
    fn from(a: PhotonsArgs) -> Self {
        scatter::PhotonsOptions {
            out: a.out,
            replay: a.replay,
            folder: a.folder,
            budgets: a.budgets,
            draws: a.draws,
            only: a.only,
        }
    }
}

impl From<ModelsArgs> for scatter::ModelsOptions {
    fn from(a: ModelsArgs) -> Self {
        scatter::ModelsOptions {
            out: a.out,
            mask_folder: a.mask_folder,
            clear_folder: a.clear_folder,
        }
    }
}

impl From<AllArgs> for scatter::AllScatterOptions {
    fn from(a: AllArgs) -> Self {
        scatter::AllScatterOptions {
            out: a.out,
            repeat: a.repeat,
        }
    }
}

impl From<TagsArgs> for tags::TagsOptions {
    fn from(a: TagsArgs) -> Self {
        tags::TagsOptions {
            out: a.out,
            draws: a.draws,
            only: a.only,
            ci: a.ci,
        }
    }
}

impl From<ThroughputArgs> for throughput::ThroughputOptions {
    fn from(a: ThroughputArgs) -> Self {
        throughput::ThroughputOptions {
            out: a.out,
            work: a.work,
            reference_python: a.reference_python,
            reference_dir: a.reference_dir,
            ingest_seconds: a.ingest_seconds,
            mc_photons: a.mc_photons,
        }
    }
}

impl From<BenchAllArgs> for throughput::AllOptions {
    fn from(a: BenchAllArgs) -> Self {
        throughput::AllOptions {
            out: a.out,
            reference_python: a.reference_python,
            reference_dir: a.reference_dir,
            draws: a.draws,
        }
    }
}
impl From<BenchLocalizeArgs> for localize::LocalizeBenchOptions {
    fn from(a: BenchLocalizeArgs) -> Self {
        localize::LocalizeBenchOptions {
            out: a.out,
            repeat: a.repeat,
            pixels: a.pixels,
            reference_python: a.reference_python,
            reference_script: a.reference_script,
            case: a.case,
            json: a.json,
        }
    }
}
