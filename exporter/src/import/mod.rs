//! Checkpoint import: state dicts from official GeoTransformer/SPEAL PyTorch checkpoints
//! (`.pth`, `.pth.tar`), safetensors files and the trainer's own checkpoints.

use std::collections::BTreeMap;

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
}

/// Reads every tensor of a safetensors file as f32 (f32, f16, bf16 and f64 are accepted).
pub fn read_safetensors(path: &std::path::Path) -> Result<StateDict, ImportError> {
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
    let st = SafeTensors::deserialize(&bytes).map_err(|e| format(e.to_string()))?;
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
            other => return Err(format(format!("tensor {name}: unsupported dtype {other:?}"))),
        };
        let shape = view.shape().to_vec();
        if shape.iter().product::<usize>() != values.len() {
            return Err(format(format!("tensor {name}: data does not match its shape")));
        }
        tensors.insert(name, TensorData { shape, values });
    }
    Ok(StateDict { tensors })
}
