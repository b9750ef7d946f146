//! `speal info`: what a blob holds and the workspace it needs.

use std::fmt::Write as _;
use std::path::Path;

use speal_core::workspace::{self, Capacity};
use speal_core::{Model, ModelConfig};

use crate::blob::AlignedBytes;

/// Errors of `speal info`.
#[derive(Debug, thiserror::Error)]
pub enum InfoError {
    /// The blob file could not be read.
    #[error("reading {path}: {source}")]
    Read {
        /// Path.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
    /// The blob or the capacity was rejected by the engine.
    #[error("{path}: {error}")]
    Engine {
        /// Path.
        path: String,
        /// Engine error.
        error: speal_core::Error,
    },
}

/// What `speal info` reports.
#[derive(Debug, Clone)]
pub struct ModelInfo {
    /// Configuration.
    pub config: ModelConfig,
    /// Tensors in the blob.
    pub tensor_count: u32,
    /// Trained scalars, counted as PyTorch counts parameters (buffers apart).
    pub parameter_count: u64,
    /// Scalars in buffers (KPConv kernel points, `div_term`).
    pub buffer_count: u64,
    /// Blob size in bytes.
    pub blob_bytes: usize,
    /// Capacity the workspace is sized for.
    pub capacity: Capacity,
    /// Exact workspace bytes.
    pub workspace_bytes: usize,
}

/// Opens the blob at `path` and sizes the workspace for `capacity`.
pub fn inspect(path: &Path, capacity: Capacity) -> Result<ModelInfo, InfoError> {
    let p = path.display().to_string();
    let bytes = AlignedBytes::read(path).map_err(|source| InfoError::Read {
        path: p.clone(),
        source,
    })?;
    let engine = |error| InfoError::Engine {
        path: p.clone(),
        error,
    };
    let model = Model::open(bytes.as_slice()).map_err(engine)?;
    let config = *model.config();
    capacity.validate(&config).map_err(engine)?;
    Ok(ModelInfo {
        config,
        tensor_count: model.tensor_count(),
        parameter_count: model.parameter_count(),
        buffer_count: model.buffer_count(),
        blob_bytes: bytes.as_slice().len(),
        capacity,
        workspace_bytes: workspace::workspace_bytes(&config, &capacity),
    })
}

impl ModelInfo {
    /// Human-readable report.
    pub fn report(&self) -> String {
        let c = &self.config;
        let mut s = String::new();
        let kind = if c.has_skeleton() {
            "SPEAL"
        } else {
            "GeoTransformer (skeleton branch off)"
        };
        let _ = writeln!(s, "model: {kind}");
        let _ = writeln!(
            s,
            "stages: {}  voxel: {} m  radius: {} m  neighbour limits: {:?}",
            c.num_stages(),
            c.backbone.init_voxel_size,
            c.backbone.init_radius,
            &c.backbone.neighbor_limits[..c.num_stages()]
        );
        let _ = writeln!(
            s,
            "widths: init {}  coarse {}  fine {}  transformer {}→{}→{} ({} heads)",
            c.backbone.init_dim,
            c.coarse_channels(),
            c.backbone.output_dim,
            c.transformer.input_dim,
            c.transformer.hidden_dim,
            c.transformer.output_dim,
            c.transformer.num_heads
        );
        let _ = writeln!(
            s,
            "skeleton points: {}  patch size: {}  superpoint correspondences: {}",
            c.skeleton.num_skeleton, c.matching.num_points_in_patch, c.matching.num_correspondences
        );
        let _ = writeln!(s, "tensors: {}", self.tensor_count);
        let _ = writeln!(
            s,
            "parameters: {} (and {} buffer values: kernel points, div_term)",
            self.parameter_count, self.buffer_count
        );
        let _ = writeln!(s, "blob bytes: {}", self.blob_bytes);
        let _ = writeln!(
            s,
            "capacity: {} points per cloud, levels {:?}",
            self.capacity.points,
            (0..c.num_stages())
                .map(|l| self.capacity.level(l))
                .collect::<Vec<_>>()
        );
        let points: usize = workspace::regions(c, &self.capacity)
            .take(c.num_stages())
            .map(|r| r.padded())
            .sum();
        let _ = writeln!(
            s,
            "workspace bytes: {} (pyramid points {points} + the static plan of tables, backbone \
             and head {}); regions with their offset and live steps:",
            self.workspace_bytes,
            self.workspace_bytes - points
        );
        let _ = writeln!(
            s,
            "stack bytes: {} beside the workspace (the budget measured on Cortex-M4F/M7 with \
             speal-micro)",
            workspace::STACK_BUDGET
        );
        for (i, r) in workspace::regions(c, &self.capacity).enumerate() {
            let level = r.level.map(|l| format!("[{l}]")).unwrap_or_default();
            let phase = format!("{:?}", r.phase).to_lowercase();
            let live = format!("{}..={}", r.first, r.last);
            let _ = writeln!(
                s,
                "  {:<8} {:<32} {:>12} @{:>10}  {live}",
                phase,
                format!("{}{level}", r.name),
                r.bytes,
                workspace::region_offset(c, &self.capacity, i),
            );
        }
        let _ = writeln!(s, "configuration: {c:#?}");
        s
    }

    /// A C header with `#define`s for firmware that embeds this blob.
    pub fn c_header(&self) -> String {
        let c = &self.config;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "/* Generated by `speal info`; sizes for one model blob. */"
        );
        let _ = writeln!(
            s,
            "#ifndef SPEAL_MODEL_CONFIG_H\n#define SPEAL_MODEL_CONFIG_H\n"
        );
        let defs: [(&str, u64); 10] = [
            ("SPEAL_MODEL_NUM_STAGES", c.num_stages() as u64),
            ("SPEAL_MODEL_NUM_SKELETON", c.skeleton.num_skeleton as u64),
            ("SPEAL_MODEL_COARSE_CHANNELS", c.coarse_channels() as u64),
            ("SPEAL_MODEL_TENSOR_COUNT", self.tensor_count as u64),
            ("SPEAL_MODEL_PARAMETER_COUNT", self.parameter_count),
            ("SPEAL_MODEL_BLOB_BYTES", self.blob_bytes as u64),
            ("SPEAL_CAPACITY_POINTS", self.capacity.points as u64),
            ("SPEAL_CAPACITY_SKELETON", self.capacity.skeleton as u64),
            ("SPEAL_WORKSPACE_BYTES", self.workspace_bytes as u64),
            ("SPEAL_MODEL_STACK_BYTES", workspace::STACK_BUDGET as u64),
        ];
        for (name, v) in defs {
            let _ = writeln!(s, "#define {name} {v}u");
        }
        for l in 0..c.num_stages() {
            let _ = writeln!(
                s,
                "#define SPEAL_CAPACITY_LEVEL{l}_POINTS {}u",
                self.capacity.level(l)
            );
        }
        let _ = writeln!(s, "\n#endif /* SPEAL_MODEL_CONFIG_H */");
        s
    }
}
