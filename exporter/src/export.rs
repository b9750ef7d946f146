//! `speal export`: a checkpoint (`.pth`, `.pth.tar`, `.safetensors`) to a model blob.
//!
//! Read the checkpoint ([`import::read_checkpoint`]), build its configuration (widths from the
//! checkpoint, the rest from a preset or a configuration file, [`import::resolve_config`]),
//! check it strictly against the configuration's tensor schema ([`import::check_schema`]),
//! write the blob with the tensors in schema order, and re-open the written file with
//! [`speal_core::Model::open`] as a self-check.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use speal_core::tensor::DType;
use speal_core::{Model, ModelConfig};

use crate::blob::{AlignedBytes, BlobWriter, WriteError};
use crate::import::{
    self, BaseConfig, ImportError, SchemaError, StateDict, check_schema, resolve_config,
};

/// What to export.
#[derive(Debug, Clone)]
pub struct ExportOptions {
    /// Checkpoint file.
    pub checkpoint: PathBuf,
    /// Preset or configuration file for what the shapes cannot tell.
    pub base: BaseConfig,
    /// Neighbour limits, one per stage (required for KITTI-layout presets).
    pub neighbor_limits: Option<Vec<u16>>,
    /// Stored element type.
    pub dtype: DType,
    /// Output blob.
    pub output: PathBuf,
}

/// What was exported.
#[derive(Debug, Clone)]
pub struct ExportSummary {
    /// Where the weights came from: the checkpoint file, or `initial weights (seed S)`.
    pub source: String,
    /// Output blob.
    pub output: PathBuf,
    /// `preset NAME` or `config file PATH`.
    pub base: String,
    /// The blob's configuration.
    pub config: ModelConfig,
    /// Stored element type.
    pub dtype: DType,
    /// Tensors in the blob.
    pub tensor_count: u32,
    /// Trained scalars, as PyTorch counts parameters.
    pub parameter_count: u64,
    /// Scalars in buffers (KPConv kernel points, `div_term`).
    pub buffer_count: u64,
    /// Blob size in bytes.
    pub blob_bytes: usize,
}

impl ExportSummary {
    /// The summary `speal export` prints.
    pub fn report(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "exported: {} -> {}", self.source, self.output.display());
        let _ = writeln!(s, "base: {}", self.base);
        let _ = writeln!(s, "config: {}", import::infer::summary(&self.config));
        let _ = writeln!(s, "dtype: {}", self.dtype.name());
        let _ = writeln!(s, "tensors: {}", self.tensor_count);
        let _ = writeln!(
            s,
            "parameters: {} (and {} buffer values)",
            self.parameter_count, self.buffer_count
        );
        let _ = writeln!(s, "bytes: {}", self.blob_bytes);
        s
    }
}

/// Errors of [`blob_from_state_dict`].
#[derive(Debug, thiserror::Error)]
pub enum BlobError {
    /// The state dict does not match the configuration.
    #[error(transparent)]
    Schema(#[from] SchemaError),
    /// Encoding the blob failed.
    #[error(transparent)]
    Write(#[from] WriteError),
}

/// Errors of [`export`]; every message names the file it is about.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// Reading the checkpoint or configuration, building the configuration, or matching the
    /// schema failed.
    #[error(transparent)]
    Import(#[from] ImportError),
    /// Encoding the blob failed.
    #[error("{path}: encoding the blob: {source}")]
    Encode {
        /// Output path.
        path: String,
        /// Cause.
        source: WriteError,
    },
    /// Writing or re-reading the output failed.
    #[error("{path}: {source}")]
    Io {
        /// Output path.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
    /// The written blob does not open (removed again).
    #[error("{path}: self-check failed, the written blob does not open: {error}")]
    SelfCheck {
        /// Output path.
        path: String,
        /// The engine's verdict.
        error: speal_core::Error,
    },
}

/// A blob of `config` holding the tensors of `sd`, checked strictly against the schema
/// (every missing, unexpected or mis-shaped key is reported at once) and written in schema
/// order, as `dtype` (f16 rounds to nearest even).
pub fn blob_from_state_dict(
    sd: &StateDict,
    config: &ModelConfig,
    dtype: DType,
) -> Result<Vec<u8>, BlobError> {
    let schema = check_schema(sd, config)?;
    let mut w = BlobWriter::new(*config)?;
    for (name, shape) in &schema {
        // check_schema guarantees presence and shape.
        let values = sd.get(name).map(|t| t.values.as_slice()).unwrap_or(&[]);
        w.push(name, *shape, dtype, values)?;
    }
    Ok(w.finish()?)
}

/// The configuration to export the checkpoint at `path` (already read into `sd`) with;
/// errors name `path`.
pub fn config_for(
    path: &Path,
    sd: &StateDict,
    base: &BaseConfig,
    neighbor_limits: Option<&[u16]>,
) -> Result<ModelConfig, ImportError> {
    resolve_config(sd, base, neighbor_limits).map_err(|source| ImportError::Config {
        path: path.display().to_string(),
        source: Box::new(source),
    })
}

/// Exports `opts.checkpoint` to `opts.output`; see the module documentation.
pub fn export(opts: &ExportOptions) -> Result<ExportSummary, ExportError> {
    let sd = import::read_checkpoint(&opts.checkpoint)?;
    let config = config_for(
        &opts.checkpoint,
        &sd,
        &opts.base,
        opts.neighbor_limits.as_deref(),
    )?;
    let source = opts.checkpoint.display().to_string();
    write_blob(&sd, &source, &config, &opts.base, opts.dtype, &opts.output)
}

/// Writes the blob of `config` holding `sd` (weights from `source`, as messages name it) to
/// `output` and re-opens it as a self-check; [`export`]'s second half.
pub fn write_blob(
    sd: &StateDict,
    source: &str,
    config: &ModelConfig,
    base: &BaseConfig,
    dtype: DType,
    output: &Path,
) -> Result<ExportSummary, ExportError> {
    let out = output.display().to_string();
    let bytes = blob_from_state_dict(sd, config, dtype).map_err(|e| match e {
        BlobError::Schema(source_error) => ExportError::Import(ImportError::Schema {
            path: source.to_string(),
            source: Box::new(source_error),
        }),
        BlobError::Write(source) => ExportError::Encode {
            path: out.clone(),
            source,
        },
    })?;
    let io = |source| ExportError::Io {
        path: out.clone(),
        source,
    };
    std::fs::write(output, &bytes).map_err(io)?;
    let written = AlignedBytes::read(output).map_err(io)?;
    let model = match Model::open(written.as_slice()) {
        Ok(m) => m,
        Err(error) => {
            // Leave no blob behind that the engine refuses.
            let _ = std::fs::remove_file(output);
            return Err(ExportError::SelfCheck { path: out, error });
        }
    };
    Ok(ExportSummary {
        source: source.to_string(),
        output: output.to_path_buf(),
        base: base.describe(),
        config: *model.config(),
        dtype,
        tensor_count: model.tensor_count(),
        parameter_count: model.parameter_count(),
        buffer_count: model.buffer_count(),
        blob_bytes: written.as_slice().len(),
    })
}
