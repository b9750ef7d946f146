//! `speal`: register point clouds, inspect and export models.
//!
//! Exit codes: 0 success, 1 failure (message on stderr), 2 usage error, 3 not yet implemented.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use speal_core::workspace::Capacity;
use speal_exporter::info;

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
    /// Register SRC to REF (arrives with the registration issue).
    Register(Rest),
    /// Evaluate a model on a benchmark (arrives with the registration issue).
    Eval(Rest),
    /// Convert a checkpoint into a blob (arrives with the backbone issue).
    Export(Rest),
    /// Train a model (arrives with the trainer).
    Train(Rest),
    /// Generate synthetic data (arrives with the trainer).
    Synth(Rest),
}

#[derive(Args)]
struct InfoArgs {
    /// Model blob (.speal).
    model: PathBuf,
    /// Capacity: input points per cloud.
    #[arg(long, default_value_t = 20_000)]
    max_points: u32,
    /// Capacity: points per cloud at levels 1.. (comma-separated; 0 = as the previous level).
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
struct Rest {
    #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
    args: Vec<String>,
}

const EXIT_FAILURE: u8 = 1;
const EXIT_NOT_IMPLEMENTED: u8 = 3;

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Info(a) => run_info(a),
        Command::Register(_) => not_yet("register", "the registration issue (end-to-end register)"),
        Command::Eval(_) => not_yet("eval", "the registration issue (end-to-end register)"),
        Command::Export(_) => not_yet("export", "the backbone issue (checkpoint import)"),
        Command::Train(_) => not_yet("train", "the trainer"),
        Command::Synth(_) => not_yet("synth", "the trainer"),
    }
}

fn not_yet(cmd: &str, issue: &str) -> ExitCode {
    eprintln!("speal {cmd}: not yet implemented (arrives with {issue})");
    ExitCode::from(EXIT_NOT_IMPLEMENTED)
}

fn run_info(a: InfoArgs) -> ExitCode {
    let mut cap = Capacity::for_points(a.max_points);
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
