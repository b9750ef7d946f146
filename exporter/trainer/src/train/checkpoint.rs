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
use speal_exporter::import::{StateDict, Storage, read_safetensors, write_safetensors_as};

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

/// Writes `ckpt` into `run`'s checkpoint folder (atomically, see the module docs), in f32.
pub fn save(run: &Path, ckpt: &Checkpoint) -> Result<(), CheckpointError> {
    save_as(run, ckpt, [Storage::F32; 2])
}

/// [`save`] with the weights in `storage[0]` and Adam's moments in `storage[1]`.
fn save_as(run: &Path, ckpt: &Checkpoint, storage: [Storage; 2]) -> Result<(), CheckpointError> {
    let dir = folder(run);
    let partial = run.join("checkpoint.partial");
    let old = run.join("checkpoint.old");
    if partial.exists() {
        std::fs::remove_dir_all(&partial).map_err(|e| file_error(&partial, e))?;
    }
    std::fs::create_dir_all(&partial).map_err(|e| file_error(&partial, e))?;
    let st = |name: &str, s: &StateDict, storage| {
        let path = partial.join(name);
        write_safetensors_as(s, None, &path, storage).map_err(|e| file_error(&path, e))
    };
    st("weights.safetensors", &ckpt.weights, storage[0])?;
    st("adam_m.safetensors", &ckpt.adam.m, storage[1])?;
    st("adam_v.safetensors", &ckpt.adam.v, storage[1])?;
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

/// The files of a run folder that [`pack`] copies as they are.
const RUN_FILES: [&str; 3] = ["config.json", "train.json", "log.jsonl"];

/// Writes a compact copy of `run` into `dest`, itself a run folder that `--resume` continues:
/// the checkpoint with f16 weights and bf16 Adam moments (a third of the f32 size; the resumed
/// run starts from the rounded values, so it is not bit-identical to an uninterrupted one),
/// the best weights in f16 when there are any, and the configuration, options and log as they
/// are. Returns the bytes written.
pub fn pack(run: &Path, dest: &Path) -> Result<u64, CheckpointError> {
    let ckpt = load(run)?;
    std::fs::create_dir_all(dest).map_err(|e| file_error(dest, e))?;
    save_as(dest, &ckpt, [Storage::F16, Storage::BF16])?;
    for name in RUN_FILES {
        let (from, to) = (run.join(name), dest.join(name));
        std::fs::copy(&from, &to).map_err(|e| file_error(&from, e))?;
    }
    let best = run.join("best.safetensors");
    if best.is_file() {
        let weights = read_safetensors(&best).map_err(|e| file_error(&best, e))?;
        let to = dest.join("best.safetensors");
        write_safetensors_as(&weights, None, &to, Storage::F16).map_err(|e| file_error(&to, e))?;
    }
    let mut bytes = 0;
    let mut count = |dir: &Path| -> Result<(), CheckpointError> {
        for entry in std::fs::read_dir(dir).map_err(|e| file_error(dir, e))? {
            let meta = entry
                .and_then(|e| e.metadata())
                .map_err(|e| file_error(dir, e))?;
            if meta.is_file() {
                bytes += meta.len();
            }
        }
        Ok(())
    };
    count(dest)?;
    count(&folder(dest))?;
    Ok(bytes)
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
    use speal_testkit::{Tol, assert_close};

    /// A checkpoint whose weights and both moments are `w`.
    fn checkpoint_of(w: StateDict, state: RunState) -> Checkpoint {
        let adam = AdamState {
            steps: state.adam_steps,
            m: w.clone(),
            v: w.clone(),
        };
        Checkpoint {
            weights: w,
            adam,
            state,
        }
    }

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
        let ckpt = checkpoint_of(
            w,
            RunState {
                step: 9,
                adam_steps: 7,
                best: Some(Best {
                    step: 5,
                    rr: 0.5,
                    ir: 0.25,
                }),
                elapsed_s: 12.0,
            },
        );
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

    #[test]
    fn pack_writes_a_resumable_compact_run() {
        let run = tempfile::tempdir().unwrap();
        let dest = tempfile::tempdir().unwrap();
        let values: Vec<f32> = (0..64).map(|i| (i as f32 - 30.0) * 0.013).collect();
        let mut w = StateDict::default();
        w.tensors.insert(
            "a.weight".into(),
            TensorData {
                shape: vec![8, 8],
                values: values.clone(),
            },
        );
        let ckpt = checkpoint_of(
            w,
            RunState {
                step: 4,
                adam_steps: 3,
                best: None,
                elapsed_s: 1.0,
            },
        );
        save(run.path(), &ckpt).unwrap();
        for name in RUN_FILES {
            std::fs::write(run.path().join(name), name).unwrap();
        }
        let bytes = pack(run.path(), dest.path()).unwrap();
        let size =
            |run: &Path, name: &str| std::fs::metadata(folder(run).join(name)).unwrap().len();
        let counted: u64 = ["weights", "adam_m", "adam_v"]
            .iter()
            .map(|n| size(dest.path(), &format!("{n}.safetensors")))
            .sum();
        assert!(
            bytes > counted,
            "{bytes} bytes reported, the tensors alone take {counted}"
        );
        // Two bytes per value instead of four (the headers differ by their 8-byte padding).
        for name in [
            "weights.safetensors",
            "adam_m.safetensors",
            "adam_v.safetensors",
        ] {
            let (full, packed) = (size(run.path(), name), size(dest.path(), name));
            assert!(
                packed + 2 * 64 <= full + 8,
                "{name}: {packed} bytes packed, {full} in f32"
            );
        }
        let back = load(dest.path()).unwrap();
        assert_eq!(back.state, ckpt.state);
        assert_eq!(back.adam.steps, 3);
        // f16 and bf16 rounding: half an ulp of 11 and 8 significant bits.
        let weights = &back.weights.tensors["a.weight"].values;
        assert_close("f16 weights", weights, &values, Tol::relative(1.0 / 2048.0));
        let moments = &back.adam.v.tensors["a.weight"].values;
        assert_close("bf16 moments", moments, &values, Tol::relative(1.0 / 256.0));
        for name in RUN_FILES {
            assert_eq!(
                std::fs::read_to_string(dest.path().join(name)).unwrap(),
                name
            );
        }
    }
}
