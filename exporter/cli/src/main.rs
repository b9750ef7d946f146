//! `speal`: register point clouds, inspect and export models.
//!
//! Exit codes: 0 success, 1 failure (message on stderr), 2 usage error, 3 not available in this
//! build (`register` without `--model` in a build that embeds no default model, `train` without
//! the `train` feature).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::builder::PossibleValuesParser;
use clap::{ArgGroup, Args, Parser, Subcommand, ValueEnum};
use speal_core::Preset;
use speal_core::tensor::DType;
use speal_core::workspace::Capacity;
use speal_exporter::export::{self, ExportOptions};
use speal_exporter::import::BaseConfig;
use speal_exporter::info;

mod baseline;
mod eval;
mod register;
mod synth;
#[cfg(feature = "train")]
mod train;
mod view;

#[derive(Parser)]
#[command(name = "speal", version, about = "SPEAL point cloud registration")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Show a model blob's configuration, tensors and workspace size.
    Info(InfoArgs),
    /// Register SRC to REF: print the 4×4 transform mapping SRC into REF's frame.
    Register(RegisterArgs),
    /// Evaluate a model on a dataset with the core engine: RRE, RTE, RR, IR, inliers, time.
    Eval(EvalArgs),
    /// Convert a checkpoint (.pth, .pth.tar, .safetensors) into a model blob.
    Export(ExportArgs),
    /// Train a model on a dataset: checkpoints, log, validation and the best blob in RUN_DIR.
    #[cfg(feature = "train")]
    Train(train::TrainArgs),
    /// Train a model (this build has no trainer: rebuild with the `train` feature).
    #[cfg(not(feature = "train"))]
    Train(Rest),
    /// Generate a synthetic dataset (kitti, kitti-cs, forest) in the speal-dataset/1 format.
    Synth(synth::SynthArgs),
    /// Classical baseline on a dataset: FPFH + RANSAC (+ ICP), evaluation JSON.
    Baseline(BaselineArgs),
    /// Render clouds (top and side views) into a PNG.
    View(view::ViewArgs),
}

#[derive(Args)]
#[command(
    after_help = "Parameters of Open3D's global registration tutorial for voxel size v: normals within 2v (30 neighbours), FPFH within 5v (100 neighbours), RANSAC threshold 1.5v, edge checker 0.9, confidence 0.999; ICP threshold 0.4v. IR: fraction of the feature correspondences within --ir-radius under the ground truth."
)]
struct BaselineArgs {
    /// Dataset folder (speal-dataset/1 manifest).
    #[arg(long, value_name = "DIR")]
    dataset: PathBuf,
    /// Write the evaluation report (summary and one row per pair) as JSON.
    #[arg(long, value_name = "OUT.json")]
    json: Option<PathBuf>,
    /// Refine with point-to-plane ICP.
    #[arg(long)]
    icp: bool,
    /// Voxel size v in metres (default: 0.05 for the 3dmatch setting, else 0.3).
    #[arg(long, value_name = "METRES")]
    voxel: Option<f32>,
    /// Only the first N pairs.
    #[arg(long, value_name = "N")]
    limit: Option<usize>,
    /// RANSAC seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// RANSAC's sample cap (the confidence bound usually stops earlier).
    #[arg(long, default_value_t = 100_000)]
    max_iterations: u32,
    /// Inlier-ratio radius in metres (default 2v).
    #[arg(long, value_name = "METRES")]
    ir_radius: Option<f64>,
}

#[derive(Args)]
struct InfoArgs {
    /// Model blob (.speal).
    model: PathBuf,
    /// Capacity: input points per cloud.
    #[arg(long, default_value_t = 20_000)]
    max_points: u32,
    /// Capacity: level s holds at most ⌈max-points / divisor^s⌉ points per cloud; a whole
    /// number, a decimal (`2.5`) or a fraction (`5/2`) ≥ 1.
    #[arg(long, default_value = "2", value_parser = parse_divisor)]
    level_divisor: (u32, u32),
    /// Capacity: points per cloud at levels 1.. (comma-separated; overrides the divisor rule).
    #[arg(long, value_delimiter = ',')]
    level_points: Vec<u32>,
    /// Capacity: skeleton points per cloud.
    #[arg(long, default_value_t = 64)]
    max_skeleton: u32,
    /// Capacity: dense correspondences (0 = the model's worst case).
    #[arg(long, default_value_t = 0)]
    max_correspondences: u32,
    /// Also write a C header with `#define`s for firmware.
    #[arg(long, value_name = "FILE")]
    c_header: Option<PathBuf>,
    /// Print only the blob's configuration, as the JSON that `speal export --config` reads.
    #[arg(long)]
    config_json: bool,
}

#[derive(Args)]
#[command(
    after_help = "The workspace is fitted to the pair: the pyramid's levels are built first and \
the workspace holds exactly their sizes. A cloud that forms more superpoints than \
--max-superpoints is refused before the network runs (data at another scale than the model).\n\
Clouds: .ply, .pcd, .las, .laz, KITTI .bin, .npy, .xyz, .txt. Exit codes: 0 success, \
1 failure, 2 usage error, 3 no --model and this build embeds no default model."
)]
struct RegisterArgs {
    /// Model blob; default: the model embedded in this build (models/default/ at build time;
    /// exit code 3 when the build has none).
    #[arg(long, value_name = "MODEL.speal")]
    model: Option<PathBuf>,
    /// Source cloud, mapped into the reference frame by the printed transform.
    src: PathBuf,
    /// Reference cloud.
    #[arg(value_name = "REF")]
    reference: PathBuf,
    /// Write the transform, inlier and correspondence counts, errors and timings as JSON.
    #[arg(long, value_name = "OUT.json")]
    json: Option<PathBuf>,
    /// Write the intermediate results as .npy files into DIR (created if missing).
    #[arg(long, value_name = "DIR")]
    dump: Option<PathBuf>,
    /// Ground-truth 4×4 transform (16 numbers as text, or a .npy): adds RRE (degrees) and
    /// RTE (metres).
    #[arg(long, value_name = "FILE")]
    gt: Option<PathBuf>,
    /// Render the pair before and after alignment, with the correspondences, into a PNG.
    #[arg(long, value_name = "OUT.png")]
    png: Option<PathBuf>,
    /// Refuse a cloud with more superpoints than this (the model is then probably at another
    /// scale than the data; time and memory grow with the square of the count); 0: no limit.
    #[arg(long, value_name = "N", default_value_t = speal_exporter::capacity::DEFAULT_MAX_SUPERPOINTS)]
    max_superpoints: u32,
    /// Heading search: register the source turned about z by k·360°/N (k < N) and keep the
    /// turn with the most inliers, for clouds whose relative heading may exceed what the
    /// model was trained on (the default LiDAR model: ±45°; N = 4 covers any heading, at 4–5×
    /// the time); 1: the source as given.
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=64))]
    headings: u32,
}

#[derive(Args)]
#[command(
    after_help = "Datasets: a speal-dataset/1 folder (manifest.json), the KITTI odometry layout \
(sequences/NN/velodyne, poses/; the test split, scans voxel-downsampled to 0.3 m) or 3DMatch \
fragments with benchmarks/<name>/<scene>/gt.log. A pair that cannot be read or registered keeps \
its row with the error and counts as a failure. Exit codes: 0 the run finished, 1 the model or \
dataset could not be opened or the report not written, 2 usage error."
)]
struct EvalArgs {
    /// Model blob.
    #[arg(long, value_name = "M.speal")]
    model: PathBuf,
    /// Dataset folder.
    #[arg(long, value_name = "DIR")]
    dataset: PathBuf,
    /// Write the report (summary and one row per pair) as JSON.
    #[arg(long, value_name = "OUT")]
    json: Option<PathBuf>,
    /// Evaluate only the first N pairs.
    #[arg(long, value_name = "N")]
    limit: Option<usize>,
    /// Rotation error threshold of a success, degrees (default: the dataset's).
    #[arg(long, value_name = "DEG")]
    rre: Option<f64>,
    /// Translation error threshold of a success, metres (default: the dataset's).
    #[arg(long, value_name = "M")]
    rte: Option<f64>,
    /// Refuse a cloud with more superpoints than this (the model is then probably at another
    /// scale than the data; time and memory grow with the square of the count); 0: no limit.
    #[arg(long, value_name = "N", default_value_t = speal_exporter::capacity::DEFAULT_MAX_SUPERPOINTS)]
    max_superpoints: u32,
    /// Heading search: register the source turned about z by k·360°/N (k < N) and keep the
    /// turn with the most inliers, for clouds whose relative heading may exceed what the
    /// model was trained on (the default LiDAR model: ±45°; N = 4 covers any heading, at 4–5×
    /// the time); 1: the source as given.
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=64))]
    headings: u32,
}

#[derive(Args)]
#[command(group(ArgGroup::new("base").required(true).args(["preset", "config"])))]
#[command(group(ArgGroup::new("weights").args(["from", "init"])))]
struct ExportArgs {
    /// Checkpoint: PyTorch (.pth, .pth.tar; a state dict or {'model': state_dict, ...}) or
    /// safetensors.
    #[arg(long, value_name = "CKPT")]
    from: Option<PathBuf>,
    /// No checkpoint: the initial weights `speal train` starts from (the official
    /// initialisation, facts §2–§5) drawn from SEED, e.g. to size or test firmware before a
    /// model is trained.
    #[arg(long, value_name = "SEED")]
    init: Option<u64>,
    /// Preset for what the checkpoint's shapes cannot tell (GroupNorm groups, radii, heads,
    /// neighbour limits, matching and registration parameters).
    #[arg(long, value_name = "NAME", value_parser = preset_names())]
    preset: Option<String>,
    /// JSON model configuration instead of a preset.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Neighbour limits, one per stage (required with the KITTI presets, whose official limits
    /// were never published).
    #[arg(long, value_name = "A,B,...", value_delimiter = ',', num_args = 1..)]
    neighbor_limits: Option<Vec<u16>>,
    /// Override one field of the configuration, by its dotted JSON name (repeatable), e.g.
    /// `--set backbone.group_norm=16` or `--set backbone.neighbor_limits=[40,38,36,36,38]`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Print the configuration (preset or file, after --set and --neighbor-limits) as the JSON
    /// that --config reads, and exit; no checkpoint or output is needed.
    #[arg(long)]
    print_config: bool,
    /// Stored element type.
    #[arg(long, value_enum, default_value_t = DtypeArg::F32)]
    dtype: DtypeArg,
    /// Output blob.
    #[arg(short = 'o', long = "output", value_name = "MODEL.speal")]
    output: Option<PathBuf>,
}

fn preset_names() -> PossibleValuesParser {
    PossibleValuesParser::new(Preset::ALL.map(Preset::name))
}

#[derive(Clone, Copy, ValueEnum)]
enum DtypeArg {
    F32,
    F16,
}

#[derive(Args)]
struct Rest {
    #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
    args: Vec<String>,
}

const EXIT_FAILURE: u8 = 1;
const EXIT_USAGE: u8 = 2;
const EXIT_NOT_IMPLEMENTED: u8 = 3;

/// File name of the default model under `models/default/`.
const DEFAULT_MODEL_FILE: &str = "speal-lidar.speal";
/// How reports name the embedded default model.
pub const DEFAULT_MODEL_NAME: &str = "embedded default model (speal-lidar)";

/// The default model, embedded when `models/default/speal-lidar.speal` existed at build time
/// (`build.rs`); `speal register` uses it without `--model`.
#[cfg(speal_default_model)]
static DEFAULT_MODEL: Option<&[u8]> = Some(speal_core::include_blob!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../models/default/speal-lidar.speal"
)));
#[cfg(not(speal_default_model))]
static DEFAULT_MODEL: Option<&[u8]> = None;

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Info(a) => run_info(a),
        Command::Register(a) => run_register(a),
        Command::Eval(a) => run_eval(a),
        Command::Export(a) => run_export(a),
        #[cfg(feature = "train")]
        Command::Train(a) => ExitCode::from(train::run(a) as u8),
        #[cfg(not(feature = "train"))]
        Command::Train(_) => not_yet("train", "a build with the `train` feature"),
        Command::Synth(a) => match synth::run(&a) {
            Ok(()) => ExitCode::SUCCESS,
            Err(msg) => {
                eprintln!("speal synth: {msg}");
                ExitCode::from(EXIT_FAILURE)
            }
        },
        Command::Baseline(a) => run_baseline(a),
        Command::View(a) => match view::run(&a) {
            Ok(()) => ExitCode::SUCCESS,
            Err(msg) => {
                eprintln!("speal view: {msg}");
                ExitCode::from(EXIT_FAILURE)
            }
        },
    }
}

fn run_baseline(a: BaselineArgs) -> ExitCode {
    let req = baseline::Request {
        dataset: &a.dataset,
        json: a.json.as_deref(),
        icp: a.icp,
        voxel: a.voxel,
        limit: a.limit,
        seed: a.seed,
        max_iterations: a.max_iterations,
        ir_radius: a.ir_radius,
    };
    match baseline::run(&req) {
        Ok(r) => {
            print!("{}", baseline::summary_text(&r));
            ExitCode::SUCCESS
        }
        Err(msg) => {
            eprintln!("speal baseline: {msg}");
            ExitCode::from(EXIT_FAILURE)
        }
    }
}

#[cfg(not(feature = "train"))]
fn not_yet(cmd: &str, issue: &str) -> ExitCode {
    eprintln!("speal {cmd}: not yet implemented (arrives with {issue})");
    ExitCode::from(EXIT_NOT_IMPLEMENTED)
}

fn run_eval(a: EvalArgs) -> ExitCode {
    let req = eval::Request {
        model: &a.model,
        dataset: &a.dataset,
        json: a.json.as_deref(),
        limit: a.limit,
        rre_deg: a.rre,
        rte_m: a.rte,
        max_superpoints: (a.max_superpoints > 0).then_some(a.max_superpoints),
        headings: a.headings,
    };
    match eval::run(&req) {
        Ok(()) => ExitCode::SUCCESS,
        Err(eval::Failure(msg)) => {
            eprintln!("speal eval: {msg}");
            ExitCode::from(EXIT_FAILURE)
        }
    }
}

fn run_register(a: RegisterArgs) -> ExitCode {
    let model = match (a.model.as_deref(), DEFAULT_MODEL) {
        (Some(path), _) => register::ModelSource::File(path),
        (None, Some(bytes)) => register::ModelSource::Embedded(bytes),
        (None, None) => {
            eprintln!(
                "speal register: this build embeds no default model (models/default/{DEFAULT_MODEL_FILE} \
                 was absent when it was built); pass --model MODEL.speal (a blob from `speal \
                 export` or `speal train`)"
            );
            return ExitCode::from(EXIT_NOT_IMPLEMENTED);
        }
    };
    let req = register::Request {
        model,
        src: &a.src,
        reference: &a.reference,
        json: a.json.as_deref(),
        dump: a.dump.as_deref(),
        gt: a.gt.as_deref(),
        png: a.png.as_deref(),
        max_superpoints: (a.max_superpoints > 0).then_some(a.max_superpoints),
        headings: a.headings,
    };
    match register::run(&req) {
        Ok(()) => ExitCode::SUCCESS,
        Err(register::Failure(msg)) => {
            eprintln!("speal register: {msg}");
            ExitCode::from(EXIT_FAILURE)
        }
    }
}

fn run_export(a: ExportArgs) -> ExitCode {
    let base = match (a.preset.as_deref().and_then(Preset::from_name), &a.config) {
        (Some(p), _) => BaseConfig::Preset(p),
        (None, Some(path)) => match BaseConfig::from_json_file(path) {
            Ok(b) => b,
            Err(e) => {
                eprintln!("speal export: {e}");
                return ExitCode::from(EXIT_FAILURE);
            }
        },
        // clap requires exactly one of --preset (a known name) and --config.
        (None, None) => return ExitCode::from(EXIT_USAGE),
    };
    let base = match base.with_overrides(&a.set) {
        Ok(b) => b,
        Err(e) => {
            eprintln!("speal export: {e}");
            return ExitCode::from(EXIT_FAILURE);
        }
    };
    if a.print_config {
        let mut config = base.config();
        if let Some(limits) = &a.neighbor_limits {
            let stages = config.num_stages();
            if limits.len() != stages {
                eprintln!(
                    "speal export: --neighbor-limits has {} values for {stages} stages",
                    limits.len()
                );
                return ExitCode::from(EXIT_USAGE);
            }
            config.backbone.neighbor_limits = [0; speal_core::config::MAX_STAGES];
            config.backbone.neighbor_limits[..stages].copy_from_slice(limits);
        }
        return match serde_json::to_string_pretty(&config) {
            Ok(json) => {
                println!("{json}");
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("speal export: the configuration as JSON: {e}");
                ExitCode::from(EXIT_FAILURE)
            }
        };
    }
    let Some(output) = a.output else {
        eprintln!("speal export: give the output blob with -o MODEL.speal (or --print-config)");
        return ExitCode::from(EXIT_USAGE);
    };
    let dtype = match a.dtype {
        DtypeArg::F32 => DType::F32,
        DtypeArg::F16 => DType::F16,
    };
    let done = match (a.from, a.init) {
        (Some(checkpoint), _) => export::export(&ExportOptions {
            checkpoint,
            base,
            neighbor_limits: a.neighbor_limits,
            dtype,
            output,
        })
        .map_err(|e| e.to_string()),
        (None, Some(seed)) => export_initial(seed, &base, a.neighbor_limits, dtype, &output),
        (None, None) => {
            eprintln!("speal export: give the weights with --from CKPT or --init SEED");
            return ExitCode::from(EXIT_USAGE);
        }
    };
    match done {
        Ok(summary) => {
            print!("{}", summary.report());
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("speal export: {e}");
            ExitCode::from(EXIT_FAILURE)
        }
    }
}

/// `speal export --init SEED`: the trainer's initial weights of `base` as a blob.
#[cfg(feature = "train")]
fn export_initial(
    seed: u64,
    base: &BaseConfig,
    neighbor_limits: Option<Vec<u16>>,
    dtype: DType,
    output: &std::path::Path,
) -> Result<export::ExportSummary, String> {
    let source = format!("initial weights (seed {seed})");
    let sd = speal_trainer::train::init::initial_state(&base.config(), seed)
        .map_err(|e| format!("{}: {e}", base.describe()))?;
    let config = export::config_for(
        std::path::Path::new(&source),
        &sd,
        base,
        neighbor_limits.as_deref(),
    )
    .map_err(|e| e.to_string())?;
    export::write_blob(&sd, &source, &config, base, dtype, output).map_err(|e| e.to_string())
}

#[cfg(not(feature = "train"))]
fn export_initial(
    _: u64,
    _: &BaseConfig,
    _: Option<Vec<u16>>,
    _: DType,
    _: &std::path::Path,
) -> Result<export::ExportSummary, String> {
    Err("--init needs the trainer: this speal was built without the `train` feature".into())
}

/// A level divisor `num/den` from `N`, `N.D` or `N/D`.
fn parse_divisor(text: &str) -> Result<(u32, u32), String> {
    let bad = || format!("not a divisor ≥ 1: {text:?} (use e.g. 2, 2.5 or 5/2)");
    let (num, den) = if let Some((n, d)) = text.split_once('/') {
        let n: u32 = n.trim().parse().map_err(|_| bad())?;
        let d: u32 = d.trim().parse().map_err(|_| bad())?;
        (n, d)
    } else if let Some((whole, frac)) = text.split_once('.') {
        if frac.is_empty() || frac.len() > 6 || !frac.bytes().all(|b| b.is_ascii_digit()) {
            return Err(bad());
        }
        let den = 10u32.pow(frac.len() as u32);
        let whole: u32 = whole.trim().parse().map_err(|_| bad())?;
        let frac: u32 = frac.parse().map_err(|_| bad())?;
        let num = whole.checked_mul(den).and_then(|w| w.checked_add(frac));
        (num.ok_or_else(bad)?, den)
    } else {
        (text.trim().parse().map_err(|_| bad())?, 1)
    };
    if den == 0 || num < den {
        return Err(bad());
    }
    Ok((num, den))
}

fn run_info(a: InfoArgs) -> ExitCode {
    let (num, den) = a.level_divisor;
    let mut cap = Capacity::geometric_ratio(a.max_points, num, den);
    for (i, &n) in a.level_points.iter().enumerate() {
        if i + 1 >= cap.level_points.len() {
            eprintln!("speal info: --level-points has more entries than pyramid levels");
            return ExitCode::from(EXIT_FAILURE);
        }
        cap.level_points[i + 1] = n;
    }
    cap.skeleton = a.max_skeleton;
    cap.correspondences = a.max_correspondences;
    let info = match info::inspect(&a.model, cap) {
        Ok(i) => i,
        Err(e) => {
            eprintln!("speal info: {e}");
            return ExitCode::from(EXIT_FAILURE);
        }
    };
    if a.config_json {
        return match serde_json::to_string_pretty(&info.config) {
            Ok(json) => {
                println!("{json}");
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("speal info: the configuration as JSON: {e}");
                ExitCode::from(EXIT_FAILURE)
            }
        };
    }
    print!("{}", info.report());
    if let Some(path) = a.c_header {
        if let Err(e) = std::fs::write(&path, info.c_header()) {
            eprintln!("speal info: writing {}: {e}", path.display());
            return ExitCode::from(EXIT_FAILURE);
        }
        println!("C header: {}", path.display());
    }
    ExitCode::SUCCESS
}

#[cfg(test)]
mod tests {
    use super::parse_divisor;

    #[test]
    fn level_divisors_parse() {
        assert_eq!(parse_divisor("2"), Ok((2, 1)));
        assert_eq!(parse_divisor("2.5"), Ok((25, 10)));
        assert_eq!(parse_divisor("5/2"), Ok((5, 2)));
        for bad in ["0.5", "1/2", "2/0", "x", "2.", "2.5.1", "-3", ""] {
            assert!(parse_divisor(bad).is_err(), "{bad}");
        }
    }
}
