//! Backbone parameters: KPConv, Unary, Conv and Residual blocks, decoder (facts §2–§3).

use heapless::Vec;

use crate::config::{MAX_STAGES, ModelConfig};
use crate::error::{Error, Result};
use crate::model::layers::{Linear, Norm};
use crate::model::schema::{Scope, TensorKey, TensorSource};
use crate::tensor::{Shape, TensorView};

/// Names of a Unary block's tensors under `prefix` (`mlp.*`, `norm.norm.*`).
macro_rules! unary_names {
    ($p:literal) => {
        UnaryNames {
            weight: concat!($p, "mlp.weight"),
            bias: concat!($p, "mlp.bias"),
            norm_weight: concat!($p, "norm.norm.weight"),
            norm_bias: concat!($p, "norm.norm.bias"),
        }
    };
}

struct UnaryNames {
    weight: &'static str,
    bias: &'static str,
    norm_weight: &'static str,
    norm_bias: &'static str,
}

/// `UnaryBlock` / `LastUnaryBlock`: Linear, then GroupNorm unless it is the last block (facts §3.2).
#[derive(Debug, Clone, Copy)]
pub struct Unary<'a> {
    /// `mlp`.
    pub mlp: Linear<'a>,
    /// `norm.norm` (GroupNorm); `None` for `LastUnaryBlock`.
    pub norm: Option<Norm<'a>>,
}

impl<'a> Unary<'a> {
    fn load(
        src: &mut impl TensorSource<'a>,
        scope: Scope,
        n: UnaryNames,
        inp: usize,
        out: usize,
        with_norm: bool,
    ) -> Result<Self> {
        let mlp = Linear::load(src, scope, (n.weight, n.bias), inp, out)?;
        let norm = if with_norm {
            Some(Norm::load(src, scope, (n.norm_weight, n.norm_bias), out)?)
        } else {
            None
        };
        Ok(Unary { mlp, norm })
    }
}

/// Rigid KPConv with linear influence (facts §2): weights `[K, C_in, C_out]`, bias, kernel points.
#[derive(Debug, Clone, Copy)]
pub struct KpConv<'a> {
    /// `KPConv.weights` `[K, C_in, C_out]`.
    pub weights: TensorView<'a>,
    /// `KPConv.bias` `[C_out]`.
    pub bias: TensorView<'a>,
    /// `KPConv.kernel_points` `[K, 3]` (random per layer; always loaded, never regenerated).
    pub kernel_points: TensorView<'a>,
}

impl<'a> KpConv<'a> {
    fn load(
        src: &mut impl TensorSource<'a>,
        scope: Scope,
        k: usize,
        inp: usize,
        out: usize,
    ) -> Result<Self> {
        Ok(KpConv {
            weights: src.tensor(
                TensorKey::new(scope, "KPConv.weights"),
                Shape::d3(k, inp, out),
            )?,
            bias: src.tensor(TensorKey::new(scope, "KPConv.bias"), Shape::d1(out))?,
            kernel_points: src.tensor(
                TensorKey::new(scope, "KPConv.kernel_points"),
                Shape::d2(k, 3),
            )?,
        })
    }
}

/// `ConvBlock`: KPConv → GroupNorm → LeakyReLU (encoder1_1).
#[derive(Debug, Clone, Copy)]
pub struct ConvBlock<'a> {
    /// `KPConv`.
    pub kpconv: KpConv<'a>,
    /// `norm.norm`.
    pub norm: Norm<'a>,
}

/// `ResidualBlock` (facts §3.2): unary1 → KPConv → norm_conv → unary2, plus the shortcut.
#[derive(Debug, Clone, Copy)]
pub struct ResidualBlock<'a> {
    /// Queries are the next-coarser level; the shortcut max-pools over the subsampling table.
    pub strided: bool,
    /// `unary1` (in → mid, with LeakyReLU).
    pub unary1: Unary<'a>,
    /// `KPConv` (mid → mid).
    pub kpconv: KpConv<'a>,
    /// `norm_conv.norm`.
    pub norm_conv: Norm<'a>,
    /// `unary2` (mid → out, no activation).
    pub unary2: Unary<'a>,
    /// `unary_shortcut` (in → out) when in ≠ out; identity otherwise.
    pub shortcut: Option<Unary<'a>>,
}

impl<'a> ResidualBlock<'a> {
    fn load(
        src: &mut impl TensorSource<'a>,
        scope: Scope,
        k: usize,
        inp: usize,
        out: usize,
        strided: bool,
    ) -> Result<Self> {
        let mid = out / 4;
        Ok(ResidualBlock {
            strided,
            unary1: Unary::load(src, scope, unary_names!("unary1."), inp, mid, true)?,
            kpconv: KpConv::load(src, scope, k, mid, mid)?,
            norm_conv: Norm::load(
                src,
                scope,
                ("norm_conv.norm.weight", "norm_conv.norm.bias"),
                mid,
            )?,
            unary2: Unary::load(src, scope, unary_names!("unary2."), mid, out, true)?,
            shortcut: if inp != out {
                Some(Unary::load(
                    src,
                    scope,
                    unary_names!("unary_shortcut."),
                    inp,
                    out,
                    true,
                )?)
            } else {
                None
            },
        })
    }
}

/// One encoder block.
// The weights are built once per model and never moved on a hot path; without a heap there is
// nothing to box the larger variant into.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy)]
pub enum EncoderBlock<'a> {
    /// The first block (`encoder1_1`).
    Conv(ConvBlock<'a>),
    /// Every other block.
    Residual(ResidualBlock<'a>),
}

/// All backbone parameters, per stage (facts §3.3–3.4 generalised to any stage count).
#[derive(Debug, Clone)]
pub struct BackboneWeights<'a> {
    /// `encoder[s]` = the blocks of stage s (2 at stage 0, 3 after).
    pub encoder: Vec<Vec<EncoderBlock<'a>, 3>, MAX_STAGES>,
    /// `decoder[i]` outputs stage `L−2−i` (decoder{L−1} first, decoder2 last).
    pub decoder: Vec<Unary<'a>, MAX_STAGES>,
}

impl<'a> BackboneWeights<'a> {
    /// Requests every backbone tensor of `config` from `src`, in state-dict order.
    pub fn load(config: &ModelConfig, src: &mut impl TensorSource<'a>) -> Result<Self> {
        let l = config.num_stages();
        let k = config.backbone.kernel_size as usize;
        let mut encoder = Vec::new();
        for s in 0..l {
            let mut blocks = Vec::new();
            let scope = |b: u8| Scope::Encoder {
                stage: s as u8,
                block: b,
            };
            let out = config.stage_channels(s);
            // At most three blocks per stage by construction: a full vector is a bug.
            let push = |blocks: &mut Vec<EncoderBlock<'a>, 3>, b: EncoderBlock<'a>| {
                blocks.push(b).map_err(|_| Error::Internal)
            };
            if s == 0 {
                let init = config.backbone.init_dim as usize;
                let kpconv =
                    KpConv::load(src, scope(0), k, config.backbone.input_dim as usize, init)?;
                let norm = Norm::load(src, scope(0), ("norm.norm.weight", "norm.norm.bias"), init)?;
                push(&mut blocks, EncoderBlock::Conv(ConvBlock { kpconv, norm }))?;
                let r = ResidualBlock::load(src, scope(1), k, init, out, false)?;
                push(&mut blocks, EncoderBlock::Residual(r))?;
            } else {
                let inp = config.stage_channels(s - 1);
                let r = ResidualBlock::load(src, scope(0), k, inp, inp, true)?;
                push(&mut blocks, EncoderBlock::Residual(r))?;
                let r = ResidualBlock::load(src, scope(1), k, inp, out, false)?;
                push(&mut blocks, EncoderBlock::Residual(r))?;
                let r = ResidualBlock::load(src, scope(2), k, out, out, false)?;
                push(&mut blocks, EncoderBlock::Residual(r))?;
            }
            // num_stages ≤ MAX_STAGES was validated: a full vector is a bug.
            encoder.push(blocks).map_err(|_| Error::Internal)?;
        }
        let mut decoder = Vec::new();
        for s in (1..l - 1).rev() {
            let scope = Scope::Decoder { stage: s as u8 };
            let inp = config.stage_channels(s + 1) + config.stage_channels(s);
            let last = s == 1;
            let out = if last {
                config.backbone.output_dim as usize
            } else {
                config.stage_channels(s)
            };
            let u = Unary::load(src, scope, unary_names!(""), inp, out, !last)?;
            decoder.push(u).map_err(|_| Error::Internal)?;
        }
        Ok(BackboneWeights { encoder, decoder })
    }
}
