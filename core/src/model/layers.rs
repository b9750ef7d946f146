//! Parameter groups shared by every stage: linear layers and normalisations.

use crate::error::Result;
use crate::model::schema::{Scope, TensorKey, TensorSource};
use crate::tensor::{Shape, TensorView};

/// `Linear(in→out)`: weight `[out, in]`, bias `[out]` (PyTorch layout, y = x Wᵀ + b).
#[derive(Debug, Clone, Copy)]
pub struct Linear<'a> {
    /// Weight `[out, in]`.
    pub weight: TensorView<'a>,
    /// Bias `[out]`.
    pub bias: TensorView<'a>,
}

impl<'a> Linear<'a> {
    /// Loads `{prefix}weight` and `{prefix}bias`; `names` = (weight key, bias key).
    pub fn load(
        src: &mut impl TensorSource<'a>,
        scope: Scope,
        names: (&'static str, &'static str),
        inp: usize,
        out: usize,
    ) -> Result<Self> {
        Ok(Linear {
            weight: src.tensor(TensorKey::new(scope, names.0), Shape::d2(out, inp))?,
            bias: src.tensor(TensorKey::new(scope, names.1), Shape::d1(out))?,
        })
    }
}

/// An affine normalisation (GroupNorm or LayerNorm): γ `[c]`, β `[c]`.
#[derive(Debug, Clone, Copy)]
pub struct Norm<'a> {
    /// Scale γ.
    pub weight: TensorView<'a>,
    /// Shift β.
    pub bias: TensorView<'a>,
}

impl<'a> Norm<'a> {
    /// Loads the (weight, bias) pair named by `names`.
    pub fn load(
        src: &mut impl TensorSource<'a>,
        scope: Scope,
        names: (&'static str, &'static str),
        channels: usize,
    ) -> Result<Self> {
        Ok(Norm {
            weight: src.tensor(TensorKey::new(scope, names.0), Shape::d1(channels))?,
            bias: src.tensor(TensorKey::new(scope, names.1), Shape::d1(channels))?,
        })
    }
}
