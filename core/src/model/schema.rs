//! Tensor names of the model, as PyTorch state-dict keys (facts §7, spec §2–§3).
//!
//! A [`TensorKey`] is a small `Copy` value (a scope plus a static local name) that formats to the
//! full dotted key, so errors can name a tensor without owning a string.

use core::fmt::{self, Write};

use crate::config::ModelConfig;
use crate::error::Result;
use crate::tensor::{Shape, TensorData, TensorView};

/// The module a tensor belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// `backbone.encoder{stage+1}_{block+1}` (the code's 1-based names).
    Encoder {
        /// 0-based stage.
        stage: u8,
        /// 0-based block within the stage.
        block: u8,
    },
    /// `backbone.decoder{stage+1}`.
    Decoder {
        /// 0-based stage the decoder outputs.
        stage: u8,
    },
    /// `transformer`.
    Transformer,
    /// `transformer.transformer.layers.{index}`.
    Layer {
        /// Block index.
        index: u8,
    },
    /// `sem` (Skeleton Extraction Module).
    Sem,
    /// No prefix (`optimal_transport.alpha`).
    Root,
}

/// A tensor's name: scope plus local dotted name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TensorKey {
    /// Module.
    pub scope: Scope,
    /// Name inside the module, e.g. `unary1.mlp.weight`.
    pub local: &'static str,
}

/// Longest key the engine formats (the longest real key has 65 bytes).
pub const MAX_KEY_LEN: usize = 96;

impl TensorKey {
    /// A key in `scope`.
    pub const fn new(scope: Scope, local: &'static str) -> TensorKey {
        TensorKey { scope, local }
    }

    /// The full dotted key in a fixed buffer.
    pub fn to_name(&self) -> heapless::String<MAX_KEY_LEN> {
        let mut s = heapless::String::new();
        // Keys are far shorter than MAX_KEY_LEN; an overlong one would only fail to match.
        let _ = write!(s, "{self}");
        s
    }
}

impl fmt::Display for TensorKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.scope {
            Scope::Encoder { stage, block } => {
                write!(f, "backbone.encoder{}_{}.", stage + 1, block + 1)?
            }
            Scope::Decoder { stage } => write!(f, "backbone.decoder{}.", stage + 1)?,
            Scope::Transformer => f.write_str("transformer.")?,
            Scope::Layer { index } => write!(f, "transformer.transformer.layers.{index}.")?,
            Scope::Sem => f.write_str("sem.")?,
            Scope::Root => {}
        }
        f.write_str(self.local)
    }
}

/// Where the model loader takes its tensors from: a blob at run time, or a recorder that lists
/// the schema. Each call names one tensor and the shape the configuration implies.
pub trait TensorSource<'a> {
    /// The tensor `key` of shape `shape`.
    fn tensor(&mut self, key: TensorKey, shape: Shape) -> Result<TensorView<'a>>;
}

/// A source that reports every requested tensor to a callback and returns empty views.
#[derive(Debug)]
pub struct Recorder<F>(pub F);

impl<'a, F: FnMut(TensorKey, Shape)> TensorSource<'a> for Recorder<F> {
    fn tensor(&mut self, key: TensorKey, shape: Shape) -> Result<TensorView<'a>> {
        (self.0)(key, shape);
        Ok(TensorView {
            shape,
            data: TensorData::F32(&[]),
        })
    }
}

/// Calls `f` with every tensor the configuration needs, in state-dict order.
///
/// The list comes from running the model loader itself, so it cannot drift from what
/// [`crate::Model::open`] requires.
pub fn for_each_tensor(config: &ModelConfig, f: impl FnMut(TensorKey, Shape)) -> Result<()> {
    config.validate()?;
    crate::model::Weights::load(config, &mut Recorder(f)).map(|_| ())
}

/// Number of tensors and of scalars the configuration needs.
pub fn counts(config: &ModelConfig) -> Result<(usize, usize)> {
    let (mut tensors, mut scalars) = (0usize, 0usize);
    for_each_tensor(config, |_, shape| {
        tensors += 1;
        scalars += shape.numel().unwrap_or(0);
    })?;
    Ok((tensors, scalars))
}
