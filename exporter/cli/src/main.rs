//! `speal`: register point clouds, inspect and export models.
//!
//! Exit codes: 0 success, 1 failure (message on stderr), 2 usage error, 3 not yet implemented
//! (including `register` without `--model`: there is no embedded default model yet).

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

mod register;
mod synth;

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
    /// Evaluate a model on a benchmark (arrives with the registration issue).
    Eval(Rest),
    /// Convert a checkpoint (.pth, .pth.tar, .safetensors) into a model blob.
    Export(ExportArgs),
    /// Train a model (arrives with the trainer).
    Train(Rest),
    /// Generate a synthetic dataset (kitti, kitti-cs, forest) in the speal-dataset/1 format.
    Synth(synth::SynthArgs),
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
}

#[derive(Args)]
#[command(
    after_help = "The workspace is sized for the larger cloud at every pyramid level \
(Capacity::for_points(max(n_ref, n_src))), a safe choice on a host with ample memory.\n\
Clouds: .ply, .pcd, .las, .laz, KITTI .bin, .npy, .xyz, .txt. Exit codes: 0 success, \
1 failure, 2 usage error, 3 no default model yet (pass --model)."
)]
struct RegisterArgs {
    /// Model blob. There is no embedded trained default model yet, so this is required in
    /// practice (without it the command exits with code 3).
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
}

#[derive(Args)]
#[command(group(ArgGroup::new("base").required(true).args(["preset", "config"])))]
struct ExportArgs {
    /// Checkpoint: PyTorch (.pth, .pth.tar; a state dict or {'model': state_dict, ...}) or
    /// safetensors.
    #[arg(long, value_name = "CKPT")]
    from: PathBuf,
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
    /// Stored element type.
    #[arg(long, value_enum, default_value_t = DtypeArg::F32)]
    dtype: DtypeArg,
    /// Output blob.
    #[arg(short = 'o', long = "output", value_name = "MODEL.speal")]
    output: PathBuf,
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

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Info(a) => run_info(a),
        Command::Register(a) => run_register(a),
        Command::Eval(_) => not_yet("eval", "the registration issue (end-to-end register)"),
        Command::Export(a) => run_export(a),
        Command::Train(_) => not_yet("train", "the trainer"),
        Command::Synth(a) => match synth::run(&a) {
            Ok(()) => ExitCode::SUCCESS,
            Err(msg) => {
                eprintln!("speal synth: {msg}");
                ExitCode::from(EXIT_FAILURE)
            }
        },
    }
}

fn not_yet(cmd: &str, issue: &str) -> ExitCode {
    eprintln!("speal {cmd}: not yet implemented (arrives with {issue})");
    ExitCode::from(EXIT_NOT_IMPLEMENTED)
}

fn run_register(a: RegisterArgs) -> ExitCode {
    let Some(model) = a.model.as_deref() else {
        eprintln!(
            "speal register: no default model: an embedded trained default model is not yet \
             implemented; pass --model MODEL.speal (a blob from `speal export`)"
        );
        return ExitCode::from(EXIT_NOT_IMPLEMENTED);
    };
    let req = register::Request {
        model,
        src: &a.src,
        reference: &a.reference,
        json: a.json.as_deref(),
        dump: a.dump.as_deref(),
        gt: a.gt.as_deref(),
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
    let opts = ExportOptions {
        checkpoint: a.from,
        base,
        neighbor_limits: a.neighbor_limits,
        dtype: match a.dtype {
            DtypeArg::F32 => DType::F32,
            DtypeArg::F16 => DType::F16,
        },
        output: a.output,
    };
    match export::export(&opts) {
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
