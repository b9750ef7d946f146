//! The run folder of `speal train` and its checkpoints.
//!
//! ```text
//! RUN_DIR/config.json               the model configuration (calibrated neighbour limits
//!                                   included): `speal export --config RUN_DIR/config.json`
//! RUN_DIR/train.json                the training options the run was started with
//! RUN_DIR/log.jsonl                 one JSON object per step and per validation
//! RUN_DIR/checkpoint/weights.safetensors   weights and buffers under the official keys
//! RUN_DIR/checkpoint/adam_m.safetensors    Adam's first moments
//! RUN_DIR/checkpoint/adam_v.safetensors    Adam's second moments
//! RUN_DIR/checkpoint/state.json            step, optimiser steps, best validation so far
//! RUN_DIR/best.safetensors, best.speal     the best weights (by validation), and its blob
//! ```
//!
//! A checkpoint is written to `checkpoint.partial/` and then swapped in by renames, so an
//! interruption at any moment leaves a complete checkpoint (the new one, or `checkpoint.old/`
//! which [`load`] falls back to).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use speal_exporter::import::{StateDict, read_safetensors, write_safetensors};

use super::adam::AdamState;

/// Best validation result so far.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Best {
    /// Step after which it was measured.
    pub step: u64,
    /// Registration recall.
    pub rr: f64,
    /// Inlier ratio.
    pub ir: f64,
}

impl Best {
    /// Whether `self` beats `other`: higher RR, then higher IR.
    pub fn beats(&self, other: &Best) -> bool {
        (self.rr, self.ir) > (other.rr, other.ir)
    }
}

/// The scalar state of a run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    /// Training steps done.
    pub step: u64,
    /// Optimiser updates applied (steps with a refused update are not counted).
    pub adam_steps: u64,
    /// Best validation so far.
    pub best: Option<Best>,
    /// Training wall time so far, seconds.
    pub elapsed_s: f64,
}

/// Everything a checkpoint holds.
#[derive(Debug, Clone, PartialEq)]
pub struct Checkpoint {
    /// Weights and buffers.
    pub weights: StateDict,
    /// Optimiser moments and step count.
    pub adam: AdamState,
    /// Scalars.
    pub state: RunState,
}

/// Errors of reading or writing a run folder; the message names the file.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// A file could not be read or written.
    #[error("{path}: {reason}")]
    File {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
}

fn file_error(path: &Path, reason: impl ToString) -> CheckpointError {
    CheckpointError::File {
        path: path.to_path_buf(),
        reason: reason.to_string(),
    }
}

/// The checkpoint folder of `run`.
pub fn folder(run: &Path) -> PathBuf {
    run.join("checkpoint")
}

/// Writes `ckpt` into `run`'s checkpoint folder (atomically, see the module docs).
pub fn save(run: &Path, ckpt: &Checkpoint) -> Result<(), CheckpointError> {
    let dir = folder(run);
    let partial = run.join("checkpoint.partial");
    let old = run.join("checkpoint.old");
    if partial.exists() {
        std::fs::remove_dir_all(&partial).map_err(|e| file_error(&partial, e))?;
    }
    std::fs::create_dir_all(&partial).map_err(|e| file_error(&partial, e))?;
    let st = |name: &str, s: &StateDict| {
        let path = partial.join(name);
        write_safetensors(s, None, &path).map_err(|e| file_error(&path, e))
    };
    st("weights.safetensors", &ckpt.weights)?;
    st("adam_m.safetensors", &ckpt.adam.m)?;
    st("adam_v.safetensors", &ckpt.adam.v)?;
    let state = partial.join("state.json");
    let text = serde_json::to_string_pretty(&ckpt.state).map_err(|e| file_error(&state, e))?;
    std::fs::write(&state, text).map_err(|e| file_error(&state, e))?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(|e| file_error(&old, e))?;
    }
    if dir.exists() {
        std::fs::rename(&dir, &old).map_err(|e| file_error(&dir, e))?;
    }
    std::fs::rename(&partial, &dir).map_err(|e| file_error(&dir, e))?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(|e| file_error(&old, e))?;
    }
    Ok(())
}

/// Reads `run`'s checkpoint (or the previous one when an interrupted save left only that).
pub fn load(run: &Path) -> Result<Checkpoint, CheckpointError> {
    let mut dir = folder(run);
    if !dir.join("state.json").is_file() {
        let old = run.join("checkpoint.old");
        if old.join("state.json").is_file() {
            dir = old;
        } else {
            return Err(file_error(
                &dir,
                "no checkpoint to resume from (start without --resume)",
            ));
        }
    }
    let st = |name: &str| {
        let path = dir.join(name);
        read_safetensors(&path).map_err(|e| file_error(&path, e))
    };
    let state_path = dir.join("state.json");
    let text = std::fs::read_to_string(&state_path).map_err(|e| file_error(&state_path, e))?;
    let state: RunState = serde_json::from_str(&text).map_err(|e| file_error(&state_path, e))?;
    Ok(Checkpoint {
        weights: st("weights.safetensors")?,
        adam: AdamState {
            steps: state.adam_steps,
            m: st("adam_m.safetensors")?,
            v: st("adam_v.safetensors")?,
        },
        state,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use speal_exporter::import::TensorData;

    #[test]
    fn save_and_load_round_trip_exactly() {
        let run = tempfile::tempdir().unwrap();
        let mut w = StateDict::default();
        w.tensors.insert(
            "a.weight".into(),
            TensorData {
                shape: vec![2, 2],
                values: vec![1.0, -0.0, f32::MIN_POSITIVE, 3.5e-30],
            },
        );
        w.tensors.insert(
            "optimal_transport.alpha".into(),
            TensorData {
                shape: vec![],
                values: vec![1.25],
            },
        );
        let mut adam = AdamState {
            steps: 7,
            ..Default::default()
        };
        adam.m = w.clone();
        adam.v = w.clone();
        let ckpt = Checkpoint {
            weights: w,
            adam,
            state: RunState {
                step: 9,
                adam_steps: 7,
                best: Some(Best {
                    step: 5,
                    rr: 0.5,
                    ir: 0.25,
                }),
                elapsed_s: 12.0,
            },
        };
        assert!(load(run.path()).is_err());
        save(run.path(), &ckpt).unwrap();
        save(run.path(), &ckpt).unwrap();
        let back = load(run.path()).unwrap();
        assert_eq!(back, ckpt);
        let bits = |c: &Checkpoint| -> Vec<u32> {
            c.weights.tensors["a.weight"]
                .values
                .iter()
                .map(|v| v.to_bits())
                .collect()
        };
        assert_eq!(bits(&back), bits(&ckpt));
        // An interrupted swap: only the old folder is left.
        std::fs::rename(folder(run.path()), run.path().join("checkpoint.old")).unwrap();
        assert_eq!(load(run.path()).unwrap(), ckpt);
    }
}
