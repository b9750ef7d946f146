//! Blob writer (format v1, `core/BLOB_FORMAT.md`), the counterpart of `speal_core::blob`.
//!
//! Prefix layout, CRC and alignment constants come from speal-core, so reader and writer share
//! one definition of the format.

use std::path::Path;

use half::f16;
use speal_core::blob::{
    FORMAT_VERSION, PAYLOAD_ALIGN, PREFIX_LEN, Prefix, TENSOR_ALIGN, TensorEntry, blob_crc,
};
use speal_core::config::ModelConfig;
use speal_core::model::schema;
use speal_core::tensor::{DType, Shape};

/// Errors of blob writing.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    /// The configuration is out of range.
    #[error("invalid model configuration: {0}")]
    Config(speal_core::Error),
    /// A tensor's element count does not match its shape.
    #[error("tensor {name}: {len} values for shape {shape}")]
    Length {
        /// Tensor name.
        name: String,
        /// Values given.
        len: usize,
        /// Declared shape.
        shape: Shape,
    },
    /// A tensor name appears twice.
    #[error("tensor {0} written twice")]
    Duplicate(String),
    /// The header does not fit the format's limits.
    #[error("blob header too large")]
    TooLarge,
    /// Encoding failed.
    #[error("encoding the blob header: {0}")]
    Encode(#[from] postcard::Error),
    /// Writing the file failed.
    #[error("writing {path}: {source}")]
    Io {
        /// Output path.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
}

struct Pending {
    name: String,
    dtype: DType,
    shape: Shape,
    bytes: Vec<u8>,
}

/// Collects tensors and writes a v1 blob.
pub struct BlobWriter {
    config: ModelConfig,
    tensors: Vec<Pending>,
}

impl std::fmt::Debug for BlobWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BlobWriter")
            .field("tensors", &self.tensors.len())
            .finish()
    }
}

impl BlobWriter {
    /// A writer for `config` (validated here).
    pub fn new(config: ModelConfig) -> Result<Self, WriteError> {
        config.validate().map_err(WriteError::Config)?;
        Ok(BlobWriter {
            config,
            tensors: Vec::new(),
        })
    }

    /// Adds a tensor, stored as `dtype` (f16 rounds to nearest even).
    pub fn push(
        &mut self,
        name: &str,
        shape: Shape,
        dtype: DType,
        values: &[f32],
    ) -> Result<(), WriteError> {
        if shape.numel() != Some(values.len()) {
            return Err(WriteError::Length {
                name: name.to_owned(),
                len: values.len(),
                shape,
            });
        }
        if self.tensors.iter().any(|t| t.name == name) {
            return Err(WriteError::Duplicate(name.to_owned()));
        }
        let bytes = match dtype {
            DType::F32 => values.iter().flat_map(|v| v.to_le_bytes()).collect(),
            DType::F16 => values
                .iter()
                .flat_map(|v| f16::from_f32(*v).to_le_bytes())
                .collect(),
        };
        self.tensors.push(Pending {
            name: name.to_owned(),
            dtype,
            shape,
            bytes,
        });
        Ok(())
    }

    /// The blob bytes: prefix, postcard header (config, count, table), 64-aligned payload.
    pub fn finish(self) -> Result<Vec<u8>, WriteError> {
        let mut payload = Vec::new();
        let mut entries = Vec::with_capacity(self.tensors.len());
        for t in &self.tensors {
            let offset = payload.len().next_multiple_of(TENSOR_ALIGN);
            payload.resize(offset, 0);
            payload.extend_from_slice(&t.bytes);
            entries.push((offset as u64, t));
        }
        let mut header = postcard::to_allocvec(&self.config)?;
        let count = u32::try_from(entries.len()).map_err(|_| WriteError::TooLarge)?;
        header.extend(postcard::to_allocvec(&count)?);
        for (offset, t) in &entries {
            let e = TensorEntry {
                name: &t.name,
                dtype: t.dtype,
                shape: t.shape,
                offset: *offset,
            };
            header.extend(postcard::to_allocvec(&e)?);
        }
        let header_len = u32::try_from(header.len()).map_err(|_| WriteError::TooLarge)?;
        let mut prefix = Prefix {
            version: FORMAT_VERSION,
            header_len,
            payload_len: payload.len() as u64,
            crc: 0,
            reserved: 0,
        };
        let payload_offset = prefix.payload_offset() as usize;
        debug_assert_eq!(payload_offset % PAYLOAD_ALIGN, 0);
        let mut out = Vec::with_capacity(payload_offset + payload.len());
        out.extend_from_slice(&prefix.encode());
        out.extend_from_slice(&header);
        out.resize(payload_offset, 0);
        out.extend_from_slice(&payload);
        debug_assert!(out.len() >= PREFIX_LEN);
        prefix.crc = blob_crc(&out);
        out[..PREFIX_LEN].copy_from_slice(&prefix.encode());
        Ok(out)
    }
}

/// Writes a blob for `config` with every tensor of its schema taken from `value(name, shape)`.
pub fn blob_from_fn(
    config: &ModelConfig,
    dtype: DType,
    mut value: impl FnMut(&str, Shape) -> Vec<f32>,
) -> Result<Vec<u8>, WriteError> {
    let mut w = BlobWriter::new(*config)?;
    let mut keys = Vec::new();
    schema::for_each_tensor(config, |k, s| keys.push((k.to_string(), s)))
        .map_err(WriteError::Config)?;
    for (name, shape) in keys {
        let v = value(&name, shape);
        w.push(&name, shape, dtype, &v)?;
    }
    w.finish()
}

/// Writes `bytes` to `path`.
pub fn write_file(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    std::fs::write(path, bytes).map_err(|source| WriteError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// Bytes held at an 8-byte aligned address, as the engine's in-place views need.
#[derive(Debug, Clone)]
pub struct AlignedBytes {
    words: Vec<u64>,
    len: usize,
}

impl AlignedBytes {
    /// An aligned copy of `bytes`.
    pub fn copy_from(bytes: &[u8]) -> Self {
        let mut words = vec![0u64; bytes.len().div_ceil(8)];
        bytemuck::cast_slice_mut::<u64, u8>(&mut words)[..bytes.len()].copy_from_slice(bytes);
        AlignedBytes {
            words,
            len: bytes.len(),
        }
    }

    /// Reads a file into aligned memory.
    pub fn read(path: &Path) -> std::io::Result<Self> {
        Ok(Self::copy_from(&std::fs::read(path)?))
    }

    /// The bytes.
    pub fn as_slice(&self) -> &[u8] {
        &bytemuck::cast_slice::<u64, u8>(&self.words)[..self.len]
    }

    /// The bytes, mutably.
    pub fn as_mut_slice(&mut self) -> &mut [u8] {
        &mut bytemuck::cast_slice_mut::<u64, u8>(&mut self.words)[..self.len]
    }
}

/// A small deterministic generator (SplitMix64) for random weights and test data.
#[derive(Debug, Clone)]
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [-1, 1).
    pub fn next_f32(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

impl SplitMix64 {
    /// Values for the tensor `name` of `shape` at the scale a network keeps its activations
    /// in: the official `div_term` for the positional encoding, uniform in ±1/√fan_in for
    /// matrices (PyTorch's Linear default), uniform in [-1, 1) otherwise.
    pub fn scaled_values(&mut self, name: &str, shape: Shape) -> Vec<f32> {
        let n = shape.numel().unwrap_or(0);
        if name.ends_with("div_term") {
            let d = 2 * n;
            return (0..n)
                .map(|i| (-(2.0 * i as f64) * (10000f64).ln() / d as f64).exp() as f32)
                .collect();
        }
        let dims = shape.dims();
        let s = if dims.len() == 2 {
            1.0 / (dims[1].max(1) as f32).sqrt()
        } else {
            1.0
        };
        (0..n).map(|_| s * self.next_f32()).collect()
    }
}

/// A blob for `config` with uniform random weights in [-1, 1) from `seed`.
pub fn random_blob(config: &ModelConfig, dtype: DType, seed: u64) -> Result<Vec<u8>, WriteError> {
    let mut rng = SplitMix64(seed);
    blob_from_fn(config, dtype, |_, shape| {
        (0..shape.numel().unwrap_or(0))
            .map(|_| rng.next_f32())
            .collect()
    })
}
