//! A model opened from a blob: configuration plus every tensor, resolved and shape-checked once.

pub mod layers;
pub mod schema;

use crate::backbone::params::BackboneWeights;
use crate::blob::Blob;
use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::model::schema::{Scope, TensorKey, TensorSource};
use crate::skeleton::params::SemWeights;
use crate::tensor::{Shape, TensorView};
use crate::transformer::params::TransformerWeights;

/// Every parameter of the network, borrowed in place.
#[derive(Debug, Clone)]
pub struct Weights<'a> {
    /// KPConv-FPN backbone.
    pub backbone: BackboneWeights<'a>,
    /// Skeleton Extraction Module (skeleton models only).
    pub sem: Option<SemWeights<'a>>,
    /// Transformer.
    pub transformer: TransformerWeights<'a>,
    /// `optimal_transport.alpha`, the learnable dustbin score (facts §5.4).
    pub alpha: TensorView<'a>,
}

impl<'a> Weights<'a> {
    /// Requests every tensor of `config` from `src` in state-dict order (backbone, SEM,
    /// transformer, optimal transport). `config` must be valid.
    pub fn load(config: &ModelConfig, src: &mut impl TensorSource<'a>) -> Result<Self> {
        let backbone = BackboneWeights::load(config, src)?;
        let sem = if config.has_skeleton() {
            Some(SemWeights::load(config, src)?)
        } else {
            None
        };
        let transformer = TransformerWeights::load(config, src)?;
        let alpha = src.tensor(
            TensorKey::new(Scope::Root, "optimal_transport.alpha"),
            Shape::SCALAR,
        )?;
        Ok(Weights {
            backbone,
            sem,
            transformer,
            alpha,
        })
    }
}

/// Resolves tensors by name in a verified blob, checking shapes and counting uses.
struct BlobSource<'b, 'a> {
    blob: &'b Blob<'a>,
    used: u32,
}

impl<'a> TensorSource<'a> for BlobSource<'_, 'a> {
    fn tensor(&mut self, key: TensorKey, shape: Shape) -> Result<TensorView<'a>> {
        let name = key.to_name();
        let (_, entry) = self
            .blob
            .find(name.as_str())
            .ok_or(Error::MissingTensor { key })?;
        if entry.shape != shape {
            return Err(Error::IllShapedTensor {
                key,
                expected: shape,
                found: entry.shape,
            });
        }
        self.used += 1;
        // Entries were bounds-checked by `Blob::parse`.
        self.blob.view(&entry).ok_or(Error::MalformedHeader)
    }
}

/// An opened model: its configuration and weights, borrowing the blob bytes.
#[derive(Debug, Clone)]
pub struct Model<'a> {
    config: ModelConfig,
    weights: Weights<'a>,
    tensor_count: u32,
    parameter_count: u64,
    buffer_count: u64,
}

/// Whether the tensor `name` is a buffer rather than a trained parameter: the KPConv kernel
/// points (facts §2) and the sinusoidal embedding's `div_term` (facts §4.2), which the official
/// models hold as constants and PyTorch leaves out of `model.parameters()`.
pub fn is_buffer(name: &str) -> bool {
    name.ends_with("kernel_points") || name.ends_with("div_term")
}

impl<'a> Model<'a> {
    /// Verifies `blob` (see [`Blob::parse`]) and resolves every tensor the configuration needs.
    /// A blob with tensors the configuration does not use is rejected too
    /// ([`Error::UnexpectedTensor`]), so a mismatched blob never loads silently.
    pub fn open(blob: &'a [u8]) -> Result<Model<'a>> {
        let blob = Blob::parse(blob)?;
        let config = *blob.config();
        let mut src = BlobSource {
            blob: &blob,
            used: 0,
        };
        let weights = Weights::load(&config, &mut src)?;
        if src.used != blob.tensor_count() {
            // Names are unique, so some entry was not requested: report the first one.
            let entry = blob
                .entries()
                .position(|e| {
                    let mut needed = false;
                    let _ = schema::for_each_tensor(&config, |k, _| {
                        needed |= k.to_name().as_str() == e.name;
                    });
                    !needed
                })
                .unwrap_or(0) as u32;
            return Err(Error::UnexpectedTensor { entry });
        }
        let (mut parameter_count, mut buffer_count) = (0u64, 0u64);
        for e in blob.entries() {
            let n = e.shape.numel().unwrap_or(0) as u64;
            if is_buffer(e.name) {
                buffer_count += n;
            } else {
                parameter_count += n;
            }
        }
        Ok(Model {
            config,
            weights,
            tensor_count: blob.tensor_count(),
            parameter_count,
            buffer_count,
        })
    }

    /// The model configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The weights.
    pub fn weights(&self) -> &Weights<'a> {
        &self.weights
    }

    /// Number of tensors in the blob.
    pub fn tensor_count(&self) -> u32 {
        self.tensor_count
    }

    /// Number of trained scalars, as PyTorch counts a model's parameters: every tensor but
    /// the buffers ([`is_buffer`]).
    pub fn parameter_count(&self) -> u64 {
        self.parameter_count
    }

    /// Number of scalars in buffers: fixed tensors the checkpoint carries but training does
    /// not change ([`is_buffer`]).
    pub fn buffer_count(&self) -> u64 {
        self.buffer_count
    }
}
