//! Reference model in burn, trainable: the KPConv-FPN backbone (facts §2–§3), the Skeleton
//! Extraction Module (spec §2) and the (Skeleton-Aware) Geometric Transformer (facts §4,
//! spec §3), run together on a pair of clouds by [`CoarseHead`]; the matching stage
//! ([`matching`], facts §5.2–5.3, spec §4) and the registration stage ([`registration`], facts
//! §5.4–5.6); the whole pipeline by [`Reference::register`] (spec §1).
//!
//! Everything here is written against burn's device-dispatched tensors, so one model runs on any
//! backend the `burn` dependency enables: [`plain_device`] for inference and validation,
//! [`autodiff_device`] for training ([`training_device`]: CUDA with the `cuda` feature). A forward
//! pass on the autodiff device records a graph that is
//! only released by a backward pass, so inference belongs on the plain device (use
//! [`burn::module::Module::valid`] to move a trained model there).
//!
//! A training step (spec §5, facts §6) calls [`Reference::backbone_features`] and
//! [`Reference::coarse`] on the autodiff device, gathers the fine features of its ground-truth
//! patch pairs, then [`registration::patch_scores`] and [`registration::optimal_transport_f32`]
//! (the f32 form of [`registration::optimal_transport`], which stays the inference form).
//! `examples/step_profile.rs` times these phases.
//!
//! Trainable tensors are burn [`Param`]s; the KPConv `kernel_points` and the transformer's
//! `div_term` are plain constant tensors (buffers: loaded from the checkpoint, never trained or
//! regenerated, facts §8 item 1, §4.2).
//!
//! Weights load strictly from a [`StateDict`] under the official state-dict keys (facts §7, the
//! same names as [`speal_core::model::schema::for_each_tensor`]).

/// The burn crate this module is built on (the pinned version), for callers' tensor types.
pub use burn;

mod backbone;
mod blocks;
mod embedding;
mod kpconv;
pub mod matching;
mod pyramid;
mod register;
pub mod registration;
mod select;
mod sem;
mod transformer;

pub use backbone::{Backbone, BackboneOutput};
pub use blocks::{
    ConvBlock, GroupNorm, LayerNorm, Linear, ResidualBlock, UnaryBlock, max_pool, nearest_upsample,
    sum_rows,
};
pub use embedding::{EmbeddingProjections, sinusoidal};
pub use kpconv::KpConv;
pub use pyramid::PyramidTensors;
pub use register::{BackboneCloud, CloudOutput, Reference, RegisterOutput};
pub use sem::{Sem, SemOutput};
pub use transformer::{
    AttentionLayer, CloudCoarse, CloudTokens, CoarseHead, CoarseOutput, Transformer,
};

use burn::module::Param;
use burn::tensor::{Device, Tensor, TensorData};
use speal_core::model::schema::{Scope, TensorKey};

use speal_exporter::import::StateDict;

/// LeakyReLU slope of every backbone activation (facts §3.1, §8 item 11).
pub const LEAKY_SLOPE: f64 = 0.1;
/// GroupNorm epsilon (facts §3.1).
pub const GROUP_NORM_EPS: f64 = 1e-5;
/// LayerNorm epsilon (facts §4.3, spec §2).
pub const LAYER_NORM_EPS: f64 = 1e-5;

/// The CPU backend for inference and validation (burn's pure-Rust Flex backend).
pub fn plain_device() -> Device {
    Device::flex()
}

/// The same backend with autodiff (tests, gradient checks).
pub fn autodiff_device() -> Device {
    Device::flex().autodiff()
}

/// The device of a training step: [`autodiff_device`], or with the `cuda` feature burn's CUDA
/// backend with autodiff on the GPU that `SPEAL_CUDA_DEVICE` names (default 0; a value that is
/// not an index is an error). Validation runs the core engine on the CPU either way.
pub fn training_device() -> Result<Device> {
    #[cfg(feature = "cuda")]
    {
        let index = match std::env::var("SPEAL_CUDA_DEVICE") {
            Err(_) => 0,
            Ok(v) => v.trim().parse::<usize>().map_err(|_| {
                ReferenceError::Input(format!(
                    "SPEAL_CUDA_DEVICE={v:?}: not a GPU index (0, 1, ...)"
                ))
            })?,
        };
        Ok(Device::cuda(index).autodiff())
    }
    #[cfg(not(feature = "cuda"))]
    {
        Ok(autodiff_device())
    }
}

/// Errors of building the reference model or its inputs.
#[derive(Debug, thiserror::Error)]
pub enum ReferenceError {
    /// The state dict has no tensor under this key.
    #[error("missing tensor {0}")]
    Missing(String),
    /// The tensor's shape differs from the one the configuration implies.
    #[error("tensor {key}: shape {found:?}, expected {expected:?}")]
    Shape {
        /// Key.
        key: String,
        /// Shape the configuration implies.
        expected: Vec<usize>,
        /// Shape in the state dict.
        found: Vec<usize>,
    },
    /// The configuration is invalid.
    #[error("configuration: {0}")]
    Config(speal_core::Error),
    /// The pyramid does not fit the configuration or is inconsistent.
    #[error("pyramid: {0}")]
    Pyramid(String),
    /// The model inputs are degenerate or do not fit the model (too few superpoints for the
    /// angular neighbours or the skeleton, mismatched shapes).
    #[error("input: {0}")]
    Input(String),
    /// The engine's pyramid builder refused the input (data preparation for
    /// [`Reference::register`]).
    #[error("building the pyramid: {0}")]
    Build(speal_core::Error),
    /// A tensor could not be read back from the device.
    #[error("reading a tensor: {0}")]
    Read(String),
}

/// Result of this module.
pub type Result<T> = std::result::Result<T, ReferenceError>;

/// Strict reader of state-dict tensors onto a device.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Loader<'a> {
    pub(crate) state: &'a StateDict,
    pub(crate) device: &'a Device,
}

impl Loader<'_> {
    /// The values of `scope.local`, checked against `shape`.
    fn data<const D: usize>(
        &self,
        scope: Scope,
        local: &'static str,
        shape: [usize; D],
    ) -> Result<TensorData> {
        let key = TensorKey::new(scope, local).to_string();
        let t = self
            .state
            .get(&key)
            .ok_or_else(|| ReferenceError::Missing(key.clone()))?;
        if t.shape != shape || t.values.len() != t.numel() {
            return Err(ReferenceError::Shape {
                key,
                expected: shape.to_vec(),
                found: t.shape.clone(),
            });
        }
        Ok(TensorData::new(t.values.clone(), shape))
    }

    /// A trainable parameter.
    pub(crate) fn param<const D: usize>(
        &self,
        scope: Scope,
        local: &'static str,
        shape: [usize; D],
    ) -> Result<Param<Tensor<D>>> {
        Ok(Param::from_data(
            self.data(scope, local, shape)?,
            self.device,
        ))
    }

    /// A constant (buffer).
    pub(crate) fn constant<const D: usize>(
        &self,
        scope: Scope,
        local: &'static str,
        shape: [usize; D],
    ) -> Result<Tensor<D>> {
        Ok(Tensor::from_data(
            self.data(scope, local, shape)?,
            self.device,
        ))
    }
}
