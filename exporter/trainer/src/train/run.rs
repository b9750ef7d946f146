//! The training loop of `speal train` (spec §5, facts §6.4–6.5): data order, augmentation,
//! steps, Adam, checkpoints, validation, the log and the best model.
//!
//! Determinism: every random draw of step `s` comes from generators seeded by `(seed, s)` —
//! the pair order of an epoch is a permutation seeded by `(seed, epoch)`, the point limit,
//! augmentation and target sampling of a step by `(seed, s)` — so a run resumed from a
//! checkpoint after step `s` continues exactly as the uninterrupted run, bit for bit.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use serde_json::json;
use speal_core::tensor::DType;
use speal_core::{Model, ModelConfig};
use speal_exporter::blob::{AlignedBytes, blob_from_fn};
use speal_exporter::dataset::augment::{Augmentation, training_sample};
use speal_exporter::dataset::{Dataset, Pair};
use speal_exporter::eval::Report;
use speal_exporter::eval::run::{Engine, EvalOptions, evaluate};
use speal_exporter::import::{StateDict, read_checkpoint, write_safetensors};

use super::adam::{AdamConfig, AdamState};
use super::checkpoint::{self, Best, Checkpoint, RunState};
use super::init::{initial_state, warm_state};
use super::params::param_keys;
use super::step::{StepOutput, train_step};

/// Options of a training run (besides the model configuration).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainOptions {
    /// Seed of the initial weights and of every random draw.
    pub seed: u64,
    /// Training steps in all (one pair per step, batch 1 as the official code).
    pub steps: u64,
    /// Random subset of at most this many points per cloud when loading (facts §1.2).
    pub point_limit: usize,
    /// Training augmentation (facts §6.5); `None`: off.
    #[serde(default)]
    pub augmentation: Option<Augmentation>,
    /// Optimiser and learning-rate schedule.
    pub adam: AdamConfig,
    /// Seconds between two checkpoints.
    pub checkpoint_every_s: f64,
    /// Steps between two validations (0: once per epoch of the training set).
    pub validate_every: u64,
    /// Validation pairs at most (0: all).
    pub val_limit: usize,
    /// Trained weights (`.safetensors` or `.pth`) a new run starts from instead of the seeded
    /// initial state ([`warm_state`]: e.g. a SPEAL model from its GeoTransformer ablation).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_from: Option<PathBuf>,
    /// Show a progress bar.
    #[serde(skip)]
    pub progress: bool,
}

/// Why training stopped early.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The run folder could not be written or read.
    #[error(transparent)]
    Checkpoint(#[from] checkpoint::CheckpointError),
    /// The configuration or weights do not fit the model.
    #[error("model: {0}")]
    Model(String),
    /// The training set is empty or unreadable.
    #[error("training data: {0}")]
    Data(String),
    /// Every step of an epoch failed.
    #[error("no training step succeeded in {0} attempts; last error: {1}")]
    NoProgress(u64, String),
}

/// What a finished (or interrupted) run reports.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSummary {
    /// Steps done in all.
    pub steps: u64,
    /// Steps whose pair could not be trained on (logged with their error).
    pub skipped: u64,
    /// Whether the run stopped on an interrupt before its last step.
    pub interrupted: bool,
    /// The best validation.
    pub best: Option<Best>,
    /// Mean total loss of the first and of the last 10 % of this session's steps.
    pub loss_first_last: Option<(f64, f64)>,
}

/// Seed of the generator of `(seed, stream, index)`.
fn stream_seed(seed: u64, stream: u64, index: u64) -> u64 {
    let mut z = seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ index.rotate_left(32);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The dataset index trained on at `step`: epoch-wise permutations seeded by `(seed, epoch)`.
pub fn pair_at(seed: u64, len: usize, step: u64) -> usize {
    let epoch = step / len as u64;
    let mut order: Vec<usize> = (0..len).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(stream_seed(seed, 1, epoch)));
    order[(step % len as u64) as usize]
}

/// The training sample of `step`: point limit and augmentation of `pair`.
fn sample(opts: &TrainOptions, pair: &Pair, step: u64) -> Pair {
    let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(opts.seed, 2, step));
    match &opts.augmentation {
        Some(aug) => training_sample(pair, opts.point_limit, aug, &mut rng),
        None => speal_exporter::dataset::augment::point_limit(pair, opts.point_limit, &mut rng),
    }
}

/// The blob of `weights` for `config`.
pub fn blob_of(config: &ModelConfig, weights: &StateDict) -> Result<Vec<u8>, TrainError> {
    let mut missing = None;
    let blob = blob_from_fn(config, DType::F32, |name, _| match weights.get(name) {
        Some(t) => t.values.clone(),
        None => {
            missing.get_or_insert_with(|| name.to_string());
            Vec::new()
        }
    });
    if let Some(name) = missing {
        return Err(TrainError::Model(format!("no weight {name}")));
    }
    blob.map_err(|e| TrainError::Model(e.to_string()))
}

/// Registers the validation pairs with the core engine on `weights`.
pub fn validate(
    config: &ModelConfig,
    weights: &StateDict,
    val: &Dataset,
    limit: usize,
) -> Result<Report, TrainError> {
    let blob = AlignedBytes::copy_from(&blob_of(config, weights)?);
    let model = Model::open(blob.as_slice()).map_err(|e| TrainError::Model(e.to_string()))?;
    let opts = EvalOptions {
        thresholds: val.thresholds,
        acceptance_radius: f64::from(config.training.eval_acceptance_radius),
        limit: (limit > 0).then_some(limit),
    };
    Ok(evaluate(val, &mut Engine::new(model), &opts, |_| {}))
}

/// Appends one JSON line to the log.
fn log_line(path: &Path, value: &serde_json::Value) -> Result<(), TrainError> {
    let err = |e: std::io::Error| {
        TrainError::Checkpoint(checkpoint::CheckpointError::File {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })
    };
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(err)?;
    writeln!(f, "{value}").map_err(err)
}

fn write_json(path: &Path, value: &impl Serialize) -> Result<(), TrainError> {
    let text = serde_json::to_string_pretty(value).unwrap_or_default();
    std::fs::write(path, text + "\n").map_err(|e| {
        TrainError::Checkpoint(checkpoint::CheckpointError::File {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })
    })
}

/// Paths inside a run folder.
fn run_file(run: &Path, name: &str) -> PathBuf {
    run.join(name)
}

/// Starts (or, with `resume`, continues) a run in `run` and trains until `opts.steps` steps
/// are done or `interrupt` is raised; checkpoints every `opts.checkpoint_every_s` seconds,
/// after each validation and at exit.
pub fn train(
    config: &ModelConfig,
    opts: &TrainOptions,
    data: &Dataset,
    val: Option<&Dataset>,
    run: &Path,
    resume: bool,
    interrupt: &AtomicBool,
) -> Result<RunSummary, TrainError> {
    if data.is_empty() {
        return Err(TrainError::Data(format!(
            "{}: the training set has no pairs",
            data.root.display()
        )));
    }
    std::fs::create_dir_all(run).map_err(|e| {
        TrainError::Checkpoint(checkpoint::CheckpointError::File {
            path: run.to_path_buf(),
            reason: e.to_string(),
        })
    })?;
    let (mut weights, mut adam, mut state) = if resume {
        let c = checkpoint::load(run)?;
        // The options may change on a resume (a new learning rate, more steps): `train.json`
        // holds those now in force, and the log says from which step they apply.
        write_json(&run_file(run, "train.json"), opts)?;
        log_line(
            &run_file(run, "log.jsonl"),
            &json!({"resumed": true, "step": c.state.step, "options": opts}),
        )?;
        (c.weights, c.adam, c.state)
    } else {
        let (w, warm) = match &opts.init_from {
            None => (
                initial_state(config, opts.seed).map_err(|e| TrainError::Model(e.to_string()))?,
                None,
            ),
            Some(path) => {
                let trained = read_checkpoint(path)
                    .map_err(|e| TrainError::Model(format!("{}: {e}", path.display())))?;
                let (w, report) = warm_state(config, opts.seed, &trained)
                    .map_err(|e| TrainError::Model(format!("{}: {e}", path.display())))?;
                (w, Some(report))
            }
        };
        write_json(&run_file(run, "config.json"), config)?;
        write_json(&run_file(run, "train.json"), opts)?;
        let _ = std::fs::remove_file(run_file(run, "log.jsonl"));
        if let (Some(path), Some(r)) = (&opts.init_from, warm) {
            log_line(
                &run_file(run, "log.jsonl"),
                &json!({"init_from": path, "step": 0, "loaded": r.loaded, "fresh": r.fresh,
                        "zeroed": r.zeroed, "unused": r.unused}),
            )?;
        }
        let s = RunState {
            step: 0,
            adam_steps: 0,
            best: None,
            elapsed_s: 0.0,
        };
        (w, AdamState::default(), s)
    };
    let keys = param_keys(config).map_err(|e| TrainError::Model(e.to_string()))?;
    let log = run_file(run, "log.jsonl");
    let bar = opts.progress.then(|| progress_bar(opts.steps, state.step));
    let validate_every = if opts.validate_every == 0 {
        data.len() as u64
    } else {
        opts.validate_every
    };
    let session = Instant::now();
    let elapsed0 = state.elapsed_s;
    let mut last_ckpt = Instant::now();
    let mut losses = Vec::new();
    let mut skipped = 0u64;
    let mut failures_in_a_row = 0u64;
    let mut interrupted = false;
    let mut loaded: Option<(usize, Pair)> = None;
    while state.step < opts.steps {
        if interrupt.load(Ordering::SeqCst) {
            interrupted = true;
            break;
        }
        let step = state.step;
        let index = pair_at(opts.seed, data.len(), step);
        let t0 = Instant::now();
        let pair = match &loaded {
            Some((i, p)) if *i == index => Ok(p.clone()),
            _ => data.load(index),
        };
        let outcome = pair.map_err(|e| e.to_string()).and_then(|pair| {
            loaded = Some((index, pair.clone()));
            let s = sample(opts, &pair, step);
            let seed = stream_seed(opts.seed, 3, step);
            train_step(config, &weights, &keys, &s, seed).map_err(|e| e.to_string())
        });
        let id = &data.pairs[index].id;
        match outcome {
            Ok(StepOutput { grads, losses: l }) => {
                let lr = opts.adam.lr_at(adam.steps);
                let applied = adam.update(&opts.adam, &mut weights, &grads);
                let mut line = json!({
                    "step": step + 1, "pair": id, "lr": lr,
                    "loss": l.total, "coarse": l.coarse, "coarse_skeleton": l.coarse_skeleton,
                    "coarse_floor": l.coarse_floor, "fine_floor": l.fine_floor,
                    "fine": l.fine, "skeleton": l.skeleton, "pir": l.pir, "time_s": t0.elapsed().as_secs_f64(),
                });
                if let Err(e) = applied {
                    line["skipped"] = json!(e.to_string());
                    skipped += 1;
                } else {
                    losses.push(l.total);
                    failures_in_a_row = 0;
                }
                log_line(&log, &line)?;
                if let Some(b) = &bar {
                    b.set_message(format!(
                        "loss {:.3} (coarse {:.3} fine {:.3} skel {:.3}) PIR {:.2}",
                        l.total, l.coarse, l.fine, l.skeleton, l.pir
                    ));
                }
            }
            Err(e) => {
                skipped += 1;
                failures_in_a_row += 1;
                log_line(&log, &json!({"step": step + 1, "pair": id, "skipped": e}))?;
                if failures_in_a_row >= data.len() as u64 {
                    return Err(TrainError::NoProgress(failures_in_a_row, e));
                }
            }
        }
        state.step += 1;
        state.adam_steps = adam.steps;
        state.elapsed_s = elapsed0 + session.elapsed().as_secs_f64();
        if let Some(b) = &bar {
            b.set_position(state.step);
        }
        let validated = if let Some(val) = val
            && (state.step % validate_every == 0 || state.step == opts.steps)
        {
            let report = validate(config, &weights, val, opts.val_limit)?;
            let s = &report.summary;
            let here = Best {
                step: state.step,
                rr: s.rr,
                ir: s.ir.unwrap_or(0.0),
            };
            log_line(
                &log,
                &json!({"validation": true, "step": state.step, "pairs": s.pairs, "rr": s.rr,
                        "ir": s.ir, "rre_deg": s.rre_deg, "rte_m": s.rte_m, "time_s": s.time_s}),
            )?;
            if state.best.is_none_or(|b| here.beats(&b)) {
                state.best = Some(here);
                save_best(config, run, &weights)?;
            }
            true
        } else {
            false
        };
        if validated || last_ckpt.elapsed().as_secs_f64() >= opts.checkpoint_every_s {
            save(run, &weights, &adam, &state)?;
            last_ckpt = Instant::now();
        }
    }
    save(run, &weights, &adam, &state)?;
    if val.is_none() {
        save_best(config, run, &weights)?;
    }
    if let Some(b) = bar {
        b.finish();
    }
    let tenth = (losses.len() / 10).max(1);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    Ok(RunSummary {
        steps: state.step,
        skipped,
        interrupted,
        best: state.best,
        loss_first_last: (!losses.is_empty()).then(|| {
            (
                mean(&losses[..tenth]),
                mean(&losses[losses.len() - tenth..]),
            )
        }),
    })
}

fn save(
    run: &Path,
    weights: &StateDict,
    adam: &AdamState,
    state: &RunState,
) -> Result<(), TrainError> {
    let ckpt = Checkpoint {
        weights: weights.clone(),
        adam: adam.clone(),
        state: *state,
    };
    Ok(checkpoint::save(run, &ckpt)?)
}

/// Writes `best.safetensors` and `best.speal`.
fn save_best(config: &ModelConfig, run: &Path, weights: &StateDict) -> Result<(), TrainError> {
    let path = run_file(run, "best.safetensors");
    write_safetensors(weights, None, &path).map_err(|e| {
        TrainError::Checkpoint(checkpoint::CheckpointError::File {
            path: path.clone(),
            reason: e.to_string(),
        })
    })?;
    let blob = blob_of(config, weights)?;
    let path = run_file(run, "best.speal");
    std::fs::write(&path, blob).map_err(|e| {
        TrainError::Checkpoint(checkpoint::CheckpointError::File {
            path,
            reason: e.to_string(),
        })
    })
}

fn progress_bar(total: u64, at: u64) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(total);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} steps, ETA {eta} {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    bar.set_position(at);
    bar
}
