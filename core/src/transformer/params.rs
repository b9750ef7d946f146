//! Transformer parameters: structure embeddings, attention layers, projections
//! (facts §4.2–4.5, spec §3).

use heapless::Vec;

use crate::config::{BlockKind, MAX_BLOCKS, ModelConfig};
use crate::error::{Error, Result};
use crate::model::layers::{Linear, Norm};
use crate::model::schema::{Scope, TensorKey, TensorSource};
use crate::tensor::{Shape, TensorView};

/// Geometric structure embedding: `div_term` buffer, `proj_d`, `proj_a` (facts §4.2).
#[derive(Debug, Clone, Copy)]
pub struct StructureEmbedding<'a> {
    /// ω_i of the sinusoidal embedding, `[d/2]`.
    pub div_term: TensorView<'a>,
    /// Distance projection.
    pub proj_d: Linear<'a>,
    /// Angle projection.
    pub proj_a: Linear<'a>,
}

/// Skeleton-aware structure embedding r^s: `proj_d`, `proj_a` (spec §3.2).
#[derive(Debug, Clone, Copy)]
pub struct SkeletonEmbedding<'a> {
    /// Distance-difference projection.
    pub proj_d: Linear<'a>,
    /// Skeleton-angle projection.
    pub proj_a: Linear<'a>,
}

/// One attention layer (self or cross) with its feed-forward output block (facts §4.3–4.4).
#[derive(Debug, Clone, Copy)]
pub struct AttentionLayer<'a> {
    /// Self or cross.
    pub kind: BlockKind,
    /// Query projection.
    pub proj_q: Linear<'a>,
    /// Key projection.
    pub proj_k: Linear<'a>,
    /// Value projection.
    pub proj_v: Linear<'a>,
    /// Geometric embedding projection (self layers).
    pub proj_p: Option<Linear<'a>>,
    /// Skeleton embedding projection (self layers of skeleton models, spec §3.3).
    pub proj_s: Option<Linear<'a>>,
    /// Attention output projection `attention.linear`.
    pub linear: Linear<'a>,
    /// Post-attention LayerNorm `attention.norm`.
    pub norm: Norm<'a>,
    /// FFN `output.expand` (d → 2d).
    pub expand: Linear<'a>,
    /// FFN `output.squeeze` (2d → d).
    pub squeeze: Linear<'a>,
    /// Post-FFN LayerNorm `output.norm`.
    pub output_norm: Norm<'a>,
}

/// All transformer parameters.
#[derive(Debug, Clone)]
pub struct TransformerWeights<'a> {
    /// Geometric structure embedding.
    pub embedding: StructureEmbedding<'a>,
    /// Skeleton-aware embedding (skeleton models only).
    pub skeleton_embedding: Option<SkeletonEmbedding<'a>>,
    /// `in_proj` (C_c → d).
    pub in_proj: Linear<'a>,
    /// The blocks, in order.
    pub layers: Vec<AttentionLayer<'a>, MAX_BLOCKS>,
    /// `out_proj` (d → output).
    pub out_proj: Linear<'a>,
}

const T: Scope = Scope::Transformer;

impl<'a> TransformerWeights<'a> {
    /// Requests every transformer tensor of `config` from `src`, in state-dict order.
    pub fn load(config: &ModelConfig, src: &mut impl TensorSource<'a>) -> Result<Self> {
        let t = &config.transformer;
        let d = t.hidden_dim as usize;
        let lin = |src: &mut _, scope, names, i, o| Linear::load(src, scope, names, i, o);
        let embedding = StructureEmbedding {
            div_term: src.tensor(
                TensorKey::new(T, "embedding.embedding.div_term"),
                Shape::d1(d / 2),
            )?,
            proj_d: lin(
                src,
                T,
                ("embedding.proj_d.weight", "embedding.proj_d.bias"),
                d,
                d,
            )?,
            proj_a: lin(
                src,
                T,
                ("embedding.proj_a.weight", "embedding.proj_a.bias"),
                d,
                d,
            )?,
        };
        let skeleton_embedding = if config.has_skeleton() {
            Some(SkeletonEmbedding {
                proj_d: lin(
                    src,
                    T,
                    (
                        "skeleton_embedding.proj_d.weight",
                        "skeleton_embedding.proj_d.bias",
                    ),
                    d,
                    d,
                )?,
                proj_a: lin(
                    src,
                    T,
                    (
                        "skeleton_embedding.proj_a.weight",
                        "skeleton_embedding.proj_a.bias",
                    ),
                    d,
                    d,
                )?,
            })
        } else {
            None
        };
        let in_proj = lin(
            src,
            T,
            ("in_proj.weight", "in_proj.bias"),
            t.input_dim as usize,
            d,
        )?;
        let mut layers = Vec::new();
        for (i, &kind) in t.blocks.as_slice().iter().enumerate() {
            let s = Scope::Layer { index: i as u8 };
            let is_self = kind == BlockKind::SelfAttention;
            let proj_q = lin(
                src,
                s,
                (
                    "attention.attention.proj_q.weight",
                    "attention.attention.proj_q.bias",
                ),
                d,
                d,
            )?;
            let proj_k = lin(
                src,
                s,
                (
                    "attention.attention.proj_k.weight",
                    "attention.attention.proj_k.bias",
                ),
                d,
                d,
            )?;
            let proj_v = lin(
                src,
                s,
                (
                    "attention.attention.proj_v.weight",
                    "attention.attention.proj_v.bias",
                ),
                d,
                d,
            )?;
            let proj_p = if is_self {
                Some(lin(
                    src,
                    s,
                    (
                        "attention.attention.proj_p.weight",
                        "attention.attention.proj_p.bias",
                    ),
                    d,
                    d,
                )?)
            } else {
                None
            };
            let proj_s = if is_self && config.has_skeleton() {
                Some(lin(
                    src,
                    s,
                    (
                        "attention.attention.proj_s.weight",
                        "attention.attention.proj_s.bias",
                    ),
                    d,
                    d,
                )?)
            } else {
                None
            };
            let layer = AttentionLayer {
                kind,
                proj_q,
                proj_k,
                proj_v,
                proj_p,
                proj_s,
                linear: lin(
                    src,
                    s,
                    ("attention.linear.weight", "attention.linear.bias"),
                    d,
                    d,
                )?,
                norm: Norm::load(src, s, ("attention.norm.weight", "attention.norm.bias"), d)?,
                expand: lin(
                    src,
                    s,
                    ("output.expand.weight", "output.expand.bias"),
                    d,
                    2 * d,
                )?,
                squeeze: lin(
                    src,
                    s,
                    ("output.squeeze.weight", "output.squeeze.bias"),
                    2 * d,
                    d,
                )?,
                output_norm: Norm::load(src, s, ("output.norm.weight", "output.norm.bias"), d)?,
            };
            // blocks.len ≤ MAX_BLOCKS was validated: a full vector is a bug.
            layers.push(layer).map_err(|_| Error::Internal)?;
        }
        let out_proj = lin(
            src,
            T,
            ("out_proj.weight", "out_proj.bias"),
            d,
            t.output_dim as usize,
        )?;
        Ok(TransformerWeights {
            embedding,
            skeleton_embedding,
            in_proj,
            layers,
            out_proj,
        })
    }
}
