//! `speal train`: trains a model on a dataset (the trainer of `speal-trainer`).

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use clap::{ArgGroup, Args};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use speal_core::{ModelConfig, Preset};
use speal_exporter::dataset::Dataset;
use speal_exporter::dataset::augment::{
    Augmentation, Rotation, TRAIN_POINT_LIMIT, training_sample,
};
use speal_exporter::dataset::calibrate::calibrate;
use speal_exporter::import::BaseConfig;
use speal_trainer::train::adam::AdamConfig;
use speal_trainer::train::run::{TrainOptions, train};

/// Arguments of `speal train`.
#[derive(Args)]
#[command(group(ArgGroup::new("model").args(["preset", "config"])))]
#[command(
    after_help = "RUN_DIR receives config.json (the model configuration with the \
calibrated neighbour limits), train.json, log.jsonl (one JSON object per step and per \
validation), checkpoint/ (weights, optimiser state, step), best.safetensors and best.speal. \
Ctrl-C writes a checkpoint and exits with code 130; --resume continues bit for bit."
)]
pub struct TrainArgs {
    /// Model preset (e.g. speal-lidar, geotransformer-lidar, speal-tiny).
    #[arg(long, value_name = "NAME")]
    preset: Option<String>,
    /// JSON model configuration instead of a preset.
    #[arg(long, value_name = "FILE.json")]
    config: Option<PathBuf>,
    /// Training set (a speal-dataset/1 folder, a KITTI odometry folder or 3DMatch fragments).
    #[arg(long, value_name = "DIR", required_unless_present = "pack")]
    dataset: Option<PathBuf>,
    /// Validation set, registered with the engine once per epoch (RR, IR, RRE, RTE).
    #[arg(long, value_name = "DIR")]
    val: Option<PathBuf>,
    /// Run folder.
    #[arg(long, value_name = "RUN_DIR")]
    out: PathBuf,
    /// Training steps in all (one pair each); default: --epochs passes over the training set.
    #[arg(long)]
    steps: Option<u64>,
    /// Epochs when --steps is not given.
    #[arg(long, default_value_t = 40)]
    epochs: u64,
    /// Continue the run in RUN_DIR from its checkpoint (its config.json and seed).
    #[arg(long)]
    resume: bool,
    /// Seed of the initial weights, the data order and every random draw.
    #[arg(long, default_value_t = 7351)]
    seed: u64,
    /// Random subset of at most this many points per cloud.
    #[arg(long, default_value_t = TRAIN_POINT_LIMIT)]
    point_limit: usize,
    /// Initial learning rate (Adam).
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    /// Epochs between two learning-rate decays by 0.95.
    #[arg(long, default_value_t = 4)]
    decay_epochs: u64,
    /// Train without augmentation (noise, rotation, scale, shift).
    #[arg(long)]
    no_augment: bool,
    /// Random rotation of the augmentation: `full` (any attitude, the official draw) or
    /// `gravity` (any heading, tilts within --max-tilt-deg: for gravity-aligned data such as
    /// vehicle LiDAR and georeferenced scans; the model then expects z up).
    #[arg(long, value_enum, default_value_t = RotationArg::Full)]
    rotation: RotationArg,
    /// Largest tilt about x and about y of `--rotation gravity`, degrees.
    #[arg(long, default_value_t = 5.0)]
    max_tilt_deg: f64,
    /// Largest heading change of `--rotation gravity`, degrees (180: any heading). Below 180,
    /// the model learns only relative headings within it (scans of one drive, georeferenced
    /// blocks), and expects pairs within it.
    #[arg(long, default_value_t = 180.0)]
    max_heading_deg: f64,
    /// Start from these trained weights (.safetensors or .pth) instead of the seeded initial
    /// state: every tensor of the model they hold (same shape) is copied, the others are
    /// initialised as usual, except the skeleton-aware embedding, which starts at zero, so a
    /// SPEAL model started from its GeoTransformer ablation begins as that network.
    #[arg(long, value_name = "WEIGHTS", conflicts_with = "resume")]
    init_from: Option<PathBuf>,
    /// Keep the configuration's neighbour limits instead of calibrating them on the data.
    #[arg(long)]
    no_calibrate: bool,
    /// Minutes between two checkpoints.
    #[arg(long, default_value_t = 5.0)]
    checkpoint_minutes: f64,
    /// Steps between two validations (default: one epoch).
    #[arg(long, default_value_t = 0)]
    val_every: u64,
    /// Validation pairs at most (default: all).
    #[arg(long, default_value_t = 0)]
    val_limit: usize,
    /// Write a compact copy of RUN_DIR into DIR and exit: the checkpoint with f16 weights and
    /// bf16 Adam moments, the best weights in f16, config.json, train.json and log.jsonl; DIR
    /// is a run folder that --resume continues (from the rounded values).
    #[arg(long, value_name = "DIR", conflicts_with_all = ["resume", "preset", "config"])]
    pack: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

/// `--rotation`.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum RotationArg {
    Full,
    Gravity,
}

/// Exit code of an interrupted run (after its checkpoint is written).
const EXIT_INTERRUPTED: i32 = 130;

fn base_config(a: &TrainArgs) -> Result<ModelConfig, String> {
    if a.resume {
        let path = a.out.join("config.json");
        return BaseConfig::from_json_file(&path)
            .map(|b| b.config())
            .map_err(|e| format!("{e} (the run to resume)"));
    }
    match (&a.preset, &a.config) {
        (Some(name), _) => Preset::from_name(name).map(Preset::config).ok_or_else(|| {
            let names: Vec<_> = Preset::ALL.iter().map(|p| p.name()).collect();
            format!("unknown preset {name:?} (one of {})", names.join(", "))
        }),
        (None, Some(path)) => BaseConfig::from_json_file(path)
            .map(|b| b.config())
            .map_err(|e| e.to_string()),
        (None, None) => Err("give --preset NAME or --config FILE.json".into()),
    }
}

/// Runs the command; returns the process exit code.
pub fn run(a: TrainArgs) -> i32 {
    match run_inner(&a) {
        Ok(code) => code,
        Err(msg) => {
            eprintln!("speal train: {msg}");
            1
        }
    }
}

fn run_inner(a: &TrainArgs) -> Result<i32, String> {
    if let Some(dest) = &a.pack {
        let bytes =
            speal_trainer::train::checkpoint::pack(&a.out, dest).map_err(|e| e.to_string())?;
        println!("{}: {:.1} MB", dest.display(), bytes as f64 / 1e6);
        return Ok(0);
    }
    let Some(dataset) = &a.dataset else {
        return Err("give --dataset DIR".into());
    };
    let mut config = base_config(a)?;
    config
        .validate()
        .map_err(|e| format!("model configuration: {e}"))?;
    let data = Dataset::open(dataset).map_err(|e| e.to_string())?;
    let val = a
        .val
        .as_ref()
        .map(|v| Dataset::open(v).map_err(|e| e.to_string()))
        .transpose()?;
    if data.is_empty() {
        return Err(format!("{}: no pairs to train on", dataset.display()));
    }
    if !(a.max_tilt_deg.is_finite() && (0.0..=90.0).contains(&a.max_tilt_deg)) {
        return Err(format!(
            "--max-tilt-deg {} is not an angle in 0–90°",
            a.max_tilt_deg
        ));
    }
    if !(a.max_heading_deg.is_finite() && (0.0..=180.0).contains(&a.max_heading_deg)) {
        return Err(format!(
            "--max-heading-deg {} is not an angle in 0–180°",
            a.max_heading_deg
        ));
    }
    let rotation = match a.rotation {
        RotationArg::Full => Rotation::Full,
        RotationArg::Gravity => Rotation::Gravity {
            max_tilt_deg: a.max_tilt_deg,
            max_heading_deg: a.max_heading_deg,
        },
    };
    let augmentation = (!a.no_augment).then_some(
        match data.setting.as_deref() {
            Some("3dmatch") => Augmentation::THREEDMATCH,
            _ => Augmentation::KITTI,
        }
        .with_rotation(rotation),
    );
    if !a.resume && !a.no_calibrate {
        let samples = (0..data.len())
            .cycle()
            .take(4 * data.len())
            .enumerate()
            .map(|(k, i)| {
                data.load(i).map(|p| {
                    let mut rng =
                        ChaCha8Rng::seed_from_u64(a.seed ^ (k as u64).wrapping_mul(0x9E37));
                    match &augmentation {
                        Some(aug) => training_sample(&p, a.point_limit, aug, &mut rng),
                        None => p,
                    }
                })
            });
        let c = calibrate(&config, samples).map_err(|e| e.to_string())?;
        config = c.apply(config);
        println!(
            "neighbour limits calibrated on {} samples: {:?}{}",
            c.samples,
            c.limits,
            if c.reached_threshold {
                ""
            } else {
                " (the samples ran out before 2000 counts per level)"
            }
        );
    }
    let seed = if a.resume {
        read_seed(&a.out).unwrap_or(a.seed)
    } else {
        a.seed
    };
    let steps = a
        .steps
        .unwrap_or(a.epochs.saturating_mul(data.len() as u64));
    let opts = TrainOptions {
        seed,
        steps,
        point_limit: a.point_limit,
        augmentation,
        adam: AdamConfig {
            lr: a.lr,
            ..AdamConfig::official(a.decay_epochs.saturating_mul(data.len() as u64))
        },
        checkpoint_every_s: a.checkpoint_minutes * 60.0,
        validate_every: a.val_every,
        val_limit: a.val_limit,
        init_from: a.init_from.clone(),
        progress: !a.quiet,
    };
    let interrupt = Arc::new(AtomicBool::new(false));
    let flag = interrupt.clone();
    // A second Ctrl-C while the checkpoint is written is ignored; the handler only sets a flag.
    let _ = ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst));
    let summary = train(
        &config,
        &opts,
        &data,
        val.as_ref(),
        &a.out,
        a.resume,
        &interrupt,
    )
    .map_err(|e| e.to_string())?;
    println!(
        "steps: {} ({} skipped){}",
        summary.steps,
        summary.skipped,
        if summary.interrupted {
            ", interrupted: checkpoint written"
        } else {
            ""
        }
    );
    if let Some((first, last)) = summary.loss_first_last {
        println!("loss: first 10 % {first:.4}, last 10 % {last:.4}");
    }
    if let Some(b) = summary.best {
        println!(
            "best validation: step {}, RR {:.3}, IR {:.3}",
            b.step, b.rr, b.ir
        );
    }
    println!("run folder: {}", a.out.display());
    Ok(if summary.interrupted {
        EXIT_INTERRUPTED
    } else {
        0
    })
}

fn read_seed(run: &std::path::Path) -> Option<u64> {
    let text = std::fs::read_to_string(run.join("train.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    v.get("seed")?.as_u64()
}
