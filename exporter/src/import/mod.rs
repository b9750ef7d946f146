//! Checkpoint import: state dicts from official GeoTransformer/SPEAL PyTorch checkpoints
//! (`.pth`, `.pth.tar`), safetensors files and the trainer's own checkpoints.
//!
//! * [`read_checkpoint`] reads any of them into a [`StateDict`] (f32, dotted keys);
//! * [`resolve_config`] builds the [`speal_core::ModelConfig`] of a checkpoint: widths from
//!   its shapes, the rest from a preset or a configuration file ([`BaseConfig`]);
//! * [`check_schema`] checks a state dict against a configuration's tensor schema, reporting
//!   every missing, unexpected and mis-shaped key at once.

pub mod infer;
pub mod pth;
pub mod validate;

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

pub use infer::{BaseConfig, ConfigError, infer_config, is_kitti_layout, resolve_config};
pub use pth::read_pth;
pub use validate::{SchemaError, SchemaMismatch, ShapeMismatch, check_schema, expected_tensors};

/// One tensor of a state dict: shape (PyTorch order) and row-major f32 values.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorData {
    /// Shape; empty for a 0-d scalar.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub values: Vec<f32>,
}

impl TensorData {
    /// Element count implied by the shape.
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// A state dict: dotted PyTorch key → tensor.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StateDict {
    /// Tensors by key.
    pub tensors: BTreeMap<String, TensorData>,
}

impl StateDict {
    /// The tensor `key`, if present.
    pub fn get(&self, key: &str) -> Option<&TensorData> {
        self.tensors.get(key)
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    /// Whether there are no tensors.
    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    /// Scalars over all tensors.
    pub fn numel(&self) -> usize {
        self.tensors.values().map(TensorData::numel).sum()
    }
}

/// Errors of checkpoint import.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    /// The file could not be read.
    #[error("reading {path}: {source}")]
    Io {
        /// Path.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
    /// The file is not a checkpoint this importer understands.
    #[error("{path}: {reason}")]
    Format {
        /// Path.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// No valid configuration could be built for the checkpoint.
    #[error("{path}: {source}")]
    Config {
        /// Checkpoint path.
        path: String,
        /// Cause.
        source: Box<ConfigError>,
    },
    /// The checkpoint does not match the configuration's tensor schema.
    #[error("{path}: {source}")]
    Schema {
        /// Checkpoint path.
        path: String,
        /// Every problem found.
        source: Box<SchemaError>,
    },
}

/// Container format of a checkpoint file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CheckpointFormat {
    /// `torch.save` output: zip (PyTorch ≥ 1.6, `.pth` / `.pth.tar`), legacy pickle or tar.
    PyTorch,
    /// A safetensors file.
    Safetensors,
}

/// Whether the file name ends in `.safetensors`.
fn named_safetensors(path: &Path) -> bool {
    path.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("safetensors"))
}

/// Whether the file name looks like a PyTorch checkpoint (`.pth`, `.pt`, `.pth.tar`, `.tar`,
/// `.ckpt`, `.bin`).
fn named_pytorch(path: &Path) -> bool {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    [".pth", ".pt", ".pth.tar", ".tar", ".ckpt", ".bin"]
        .iter()
        .any(|e| name.ends_with(e))
}

/// Detects the container of `path` from its first bytes (zip, tar or pickle magic versus a
/// safetensors JSON header), the file name deciding only the message when neither matches.
pub fn detect_format(path: &Path) -> Result<CheckpointFormat, ImportError> {
    let p = path.display().to_string();
    let io = |source| ImportError::Io {
        path: p.clone(),
        source,
    };
    let file = std::fs::File::open(path).map_err(io)?;
    let len = file.metadata().map_err(io)?.len();
    let mut head = Vec::with_capacity(512);
    file.take(512).read_to_end(&mut head).map_err(io)?;
    if head.starts_with(b"PK\x03\x04") || head.starts_with(b"PK\x05\x06") {
        return Ok(CheckpointFormat::PyTorch);
    }
    if let Some(n) = head.first_chunk::<8>().map(|b| u64::from_le_bytes(*b))
        && head.get(8) == Some(&b'{')
        && n.checked_add(8).is_some_and(|end| end <= len)
    {
        return Ok(CheckpointFormat::Safetensors);
    }
    // Legacy pickle stream (protocol 2+ opens with PROTO 0x80) or a pre-0.1.10 tar archive.
    if head.first() == Some(&0x80) || head.get(257..262) == Some(b"ustar") {
        return Ok(CheckpointFormat::PyTorch);
    }
    let reason = if head.is_empty() {
        "empty file, not a checkpoint".to_owned()
    } else if named_safetensors(path) {
        "not a safetensors file (no valid header)".to_owned()
    } else if named_pytorch(path) {
        "not a PyTorch checkpoint (no zip, tar or pickle header)".to_owned()
    } else {
        "not a checkpoint: expected a PyTorch checkpoint (.pth, .pth.tar) or a safetensors file"
            .to_owned()
    };
    Err(ImportError::Format { path: p, reason })
}

/// Reads a checkpoint (`.pth`, `.pth.tar`, `.safetensors`; the content decides) into a state
/// dict of f32 tensors. PyTorch checkpoints may be bare state dicts or trainer checkpoints
/// (`{'model': state_dict, ...}`), see [`read_pth`].
pub fn read_checkpoint(path: &Path) -> Result<StateDict, ImportError> {
    match detect_format(path)? {
        CheckpointFormat::PyTorch => read_pth(path),
        CheckpointFormat::Safetensors => read_safetensors(path),
    }
}

/// Writes `state` as a safetensors file of f32 tensors under its keys (the official PyTorch
/// names), so that `speal export --from FILE` and the official code can load it; `metadata`
/// goes into the header's `__metadata__`. Written to a sibling temporary file first and renamed,
/// so an interrupted write never leaves a truncated file under `path`.
pub fn write_safetensors(
    state: &StateDict,
    metadata: Option<std::collections::HashMap<String, String>>,
    path: &Path,
) -> Result<(), ImportError> {
    write_safetensors_as(state, metadata, path, Storage::F32)
}

/// The element type a safetensors file is written in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Storage {
    /// f32, exact.
    F32,
    /// IEEE half precision (weights: 11 significant bits, magnitudes up to 65504).
    F16,
    /// bfloat16 (f32's range, 8 significant bits: Adam's moments).
    BF16,
}

/// [`write_safetensors`] in the element type `storage` (values rounded to nearest).
pub fn write_safetensors_as(
    state: &StateDict,
    metadata: Option<std::collections::HashMap<String, String>>,
    path: &Path,
    storage: Storage,
) -> Result<(), ImportError> {
    use safetensors::{Dtype, tensor::TensorView};
    let p = path.display().to_string();
    let format = |reason: String| ImportError::Format {
        path: p.clone(),
        reason,
    };
    let bytes: Vec<(&String, Vec<u8>, &[usize])> = state
        .tensors
        .iter()
        .map(|(k, t)| {
            let b = match storage {
                Storage::F32 => t.values.iter().flat_map(|v| v.to_le_bytes()).collect(),
                Storage::F16 => t
                    .values
                    .iter()
                    .flat_map(|&v| half::f16::from_f32(v).to_le_bytes())
                    .collect(),
                Storage::BF16 => t
                    .values
                    .iter()
                    .flat_map(|&v| half::bf16::from_f32(v).to_le_bytes())
                    .collect(),
            };
            (k, b, t.shape.as_slice())
        })
        .collect();
    let mut views = Vec::with_capacity(bytes.len());
    for (k, b, shape) in &bytes {
        let dtype = match storage {
            Storage::F32 => Dtype::F32,
            Storage::F16 => Dtype::F16,
            Storage::BF16 => Dtype::BF16,
        };
        let view = TensorView::new(dtype, shape.to_vec(), b)
            .map_err(|e| format(format!("tensor {k}: {e}")))?;
        views.push((k.as_str(), view));
    }
    let data =
        safetensors::serialize(views, metadata).map_err(|e| format(format!("serialising: {e}")))?;
    let tmp = path.with_extension("safetensors.partial");
    let io = |e: std::io::Error| format(format!("writing: {e}"));
    std::fs::write(&tmp, data).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

/// Reads every tensor of a safetensors file as f32 (f32, f16, bf16 and f64 are accepted).
pub fn read_safetensors(path: &Path) -> Result<StateDict, ImportError> {
    use safetensors::{Dtype, SafeTensors};
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| ImportError::Io {
        path: p.clone(),
        source,
    })?;
    let format = |reason: String| ImportError::Format {
        path: p.clone(),
        reason,
    };
    let st = SafeTensors::deserialize(&bytes)
        .map_err(|e| format(format!("not a readable safetensors file: {e}")))?;
    let mut tensors = BTreeMap::new();
    for (name, view) in st.tensors() {
        let data = view.data();
        let values: Vec<f32> = match view.dtype() {
            Dtype::F32 => data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            Dtype::F64 => data
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32)
                .collect(),
            Dtype::F16 => data
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            Dtype::BF16 => data
                .chunks_exact(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            other => {
                return Err(format(format!(
                    "tensor {name}: unsupported dtype {other:?}"
                )));
            }
        };
        let shape = view.shape().to_vec();
        if shape.iter().product::<usize>() != values.len() {
            return Err(format(format!(
                "tensor {name}: data does not match its shape"
            )));
        }
        tensors.insert(name, TensorData { shape, values });
    }
    Ok(StateDict { tensors })
}
