//! The (Skeleton-Aware) Geometric Transformer (facts §4, spec §3) and the coarse head that runs
//! SEM (spec §2) and the transformer on a pair of clouds.
//!
//! With the skeleton branch off this is exactly GeoTransformer's `GeometricTransformer`: tokens
//! are the superpoints, there is no r^s, no `proj_s` and E′ = 0.

use burn::module::Module;
use burn::tensor::activation::{relu, softmax};
use burn::tensor::{Device, Tensor};
use speal_core::ModelConfig;
use speal_core::config::{BlockKind, Reduction};
use speal_core::model::schema::Scope;

use super::blocks::{LayerNorm, Linear};
use super::embedding::{self, EmbeddingProjections, FactoredEmbedding, Reduce};
use super::sem::{Sem, SemOutput};
use super::{Loader, ReferenceError, Result};
use speal_exporter::import::StateDict;

const T: Scope = Scope::Transformer;

/// One attention block with its feed-forward output (facts §4.3–4.4, spec §3.3–3.4), under
/// `transformer.transformer.layers.ℓ.`.
#[derive(Module, Debug)]
pub struct AttentionLayer {
    /// Cross-attention (else self-attention with the structure embeddings).
    pub cross: bool,
    /// Attention heads H.
    pub num_heads: usize,
    /// `attention.attention.proj_q`.
    pub proj_q: Linear,
    /// `attention.attention.proj_k`.
    pub proj_k: Linear,
    /// `attention.attention.proj_v`.
    pub proj_v: Linear,
    /// `attention.attention.proj_p` (self layers).
    pub proj_p: Option<Linear>,
    /// `attention.attention.proj_s` (self layers of skeleton models, spec §3.3).
    pub proj_s: Option<Linear>,
    /// `attention.linear`.
    pub linear: Linear,
    /// `attention.norm`.
    pub norm: LayerNorm,
    /// `output.expand` (d → 2d).
    pub expand: Linear,
    /// `output.squeeze` (2d → d).
    pub squeeze: Linear,
    /// `output.norm`.
    pub output_norm: LayerNorm,
}

/// `[L, d]` → `[H, L, d_h]`, head as the outer channel factor (facts §8 item 25).
fn split_heads(x: Tensor<2>, h: usize) -> Tensor<3> {
    let [l, d] = x.dims();
    x.reshape([l, h, d / h]).swap_dims(0, 1)
}

/// `[H, L, d_h]` → `[L, H·d_h]`.
fn merge_heads(x: Tensor<3>) -> Tensor<2> {
    let [h, l, dh] = x.dims();
    x.swap_dims(0, 1).reshape([l, h * dh])
}

/// `[L, M, d]` → `[H, L, M, d_h]`.
#[cfg(test)]
fn split_pair_heads(e: Tensor<3>, h: usize) -> Tensor<4> {
    let [l, m, d] = e.dims();
    e.reshape([l, m, h, d / h]).permute([2, 0, 1, 3])
}

/// A Linear applied to every pair embedding, `[L, M, d]` → `[L, M, out]` (the literal
/// formulation of the pair scores, kept as the oracle of [`projected_pair_scores`]).
#[cfg(test)]
fn pair_linear(lin: &Linear, e: Tensor<3>) -> Tensor<3> {
    let [l, m, d] = e.dims();
    let y = lin.forward(e.reshape([l * m, d]));
    let [_, out] = y.dims();
    y.reshape([l, m, out])
}

/// `q_hi · E_hij` for `q` `[H, L, d_h]` and pair embeddings `E` `[H, L, M, d_h]` → `[H, L, M]`
/// (the literal formulation, oracle of [`projected_pair_scores`]).
#[cfg(test)]
fn pair_scores(q: &Tensor<3>, e: Tensor<4>) -> Tensor<3> {
    let [h, l, dh] = q.dims();
    let [_, _, m, _] = e.dims();
    e.matmul(q.clone().reshape([h, l, dh, 1]))
        .reshape([h, l, m])
}

/// `q_hi · (W r_ij + b)_h` → `[H, L, M]` for `q` `[H, L, d_h]`, pair embeddings `r` `[L, M, d]`
/// and the projection `lin` (d → d, head-major output channels, facts §8 item 25), without
/// projecting the `L·M` embeddings: the query is moved through the projection instead,
/// `(W_hᵀ q_hi) · r_ij + q_hi · b_h`, which is `H·d` multiply-adds per pair instead of `d²`
/// and never materialises the projected `[H, L, M, d_h]` tensor (nor its gradient).
fn projected_pair_scores(q: &Tensor<3>, lin: &Linear, r: &Tensor<3>) -> Tensor<3> {
    folded_pair_scores(q, lin.weight.val(), Some(lin.bias.val()), r)
}

/// [`projected_pair_scores`] for a weight `w` `[H·d_h, d]` and an optional bias `[H·d_h]`.
fn folded_pair_scores(
    q: &Tensor<3>,
    w: Tensor<2>,
    b: Option<Tensor<1>>,
    r: &Tensor<3>,
) -> Tensor<3> {
    let [h, _, dh] = q.dims();
    let [_, _, d] = r.dims();
    let qw = q.clone().matmul(w.reshape([h, dh, d]));
    let scores = r.clone().matmul(qw.permute([1, 2, 0])).permute([2, 0, 1]);
    match b {
        Some(b) => scores + q.clone().matmul(b.reshape([h, dh, 1])),
        None => scores,
    }
}

/// `q_hi · (W_s r^s_ij + b_s)_h` → `[H, L, L]` with r^s in factored form (spec §3.3): `W_s`
/// composes with `proj_d` and `proj_a` into two d × d weights, so the pair work is two
/// `H·d` dot products per pair on constant encodings.
fn skeleton_pair_scores(q: &Tensor<3>, proj_s: &Linear, rs: &FactoredEmbedding) -> Tensor<3> {
    let (pd, pa) = (&rs.proj.proj_d, &rs.proj.proj_a);
    let ws = proj_s.weight.val();
    let [d, _] = ws.dims();
    let wd = ws.clone().matmul(pd.weight.val());
    let wa = ws.clone().matmul(pa.weight.val());
    let inner = (pd.bias.val() + pa.bias.val()).reshape([d, 1]);
    let b = ws.matmul(inner).reshape([d]) + proj_s.bias.val();
    folded_pair_scores(q, wd, Some(b), &rs.pe_d) + folded_pair_scores(q, wa, None, &rs.pe_a)
}

/// E′_hi = Σ_j a_hij (r^s_ij)_h (spec §3.3) from attention `a` `[H, L, L]` (rows summing to 1)
/// and r^s in factored form: the attention averages the constant encodings, which the head's
/// rows of `proj_d` and `proj_a` then project, and the rows' unit sum carries the biases.
fn skeleton_e_prime(a: &Tensor<3>, rs: &FactoredEmbedding) -> Tensor<2> {
    let [h, _, _] = a.dims();
    let per_head = |pe: &Tensor<3>, lin: &Linear| {
        let [d, _] = lin.weight.dims();
        let mixed = a.clone().swap_dims(0, 1).matmul(pe.clone()).swap_dims(0, 1);
        mixed.matmul(lin.weight.val().reshape([h, d / h, d]).swap_dims(1, 2))
    };
    let (pd, pa) = (&rs.proj.proj_d, &rs.proj.proj_a);
    let e = merge_heads(per_head(&rs.pe_d, pd) + per_head(&rs.pe_a, pa));
    e + (pd.bias.val() + pa.bias.val()).unsqueeze::<2>()
}

impl AttentionLayer {
    fn load(
        config: &ModelConfig,
        loader: &Loader<'_>,
        index: usize,
        kind: BlockKind,
    ) -> Result<Self> {
        let d = config.transformer.hidden_dim as usize;
        let s = Scope::Layer { index: index as u8 };
        let lin = |names, i, o| Linear::load(loader, s, names, i, o);
        let is_self = kind == BlockKind::SelfAttention;
        let proj_p = if is_self {
            Some(lin(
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
        Ok(AttentionLayer {
            cross: !is_self,
            num_heads: config.transformer.num_heads as usize,
            proj_q: lin(
                (
                    "attention.attention.proj_q.weight",
                    "attention.attention.proj_q.bias",
                ),
                d,
                d,
            )?,
            proj_k: lin(
                (
                    "attention.attention.proj_k.weight",
                    "attention.attention.proj_k.bias",
                ),
                d,
                d,
            )?,
            proj_v: lin(
                (
                    "attention.attention.proj_v.weight",
                    "attention.attention.proj_v.bias",
                ),
                d,
                d,
            )?,
            proj_p,
            proj_s,
            linear: lin(("attention.linear.weight", "attention.linear.bias"), d, d)?,
            norm: LayerNorm::load(
                loader,
                s,
                ("attention.norm.weight", "attention.norm.bias"),
                d,
            )?,
            expand: lin(("output.expand.weight", "output.expand.bias"), d, 2 * d)?,
            squeeze: lin(("output.squeeze.weight", "output.squeeze.bias"), 2 * d, d)?,
            output_norm: LayerNorm::load(loader, s, ("output.norm.weight", "output.norm.bias"), d)?,
        })
    }

    /// Post-norm residual of the attention output, then the FFN block (facts §4.3).
    fn finish(&self, o: Tensor<2>, residual: Tensor<2>) -> Tensor<2> {
        let z = self.norm.forward(self.linear.forward(o) + residual);
        let h = self.squeeze.forward(relu(self.expand.forward(z.clone())));
        self.output_norm.forward(z + h)
    }

    /// Self-attention (facts §4.3, spec §3.3) on `x` `[L, d]` with r^p `[L, L, d]` and, for
    /// skeleton models, r^s. Returns the layer output and, with r^s, E′ `[L, d]`.
    pub fn forward_self(
        &self,
        x: Tensor<2>,
        rp: &Tensor<3>,
        rs: Option<&FactoredEmbedding>,
    ) -> (Tensor<2>, Option<Tensor<2>>) {
        let h = self.num_heads;
        let [_, d] = x.dims();
        let dh = d / h;
        let q = split_heads(self.proj_q.forward(x.clone()), h);
        let k = split_heads(self.proj_k.forward(x.clone()), h);
        let v = split_heads(self.proj_v.forward(x.clone()), h);
        let mut scores = q.clone().matmul(k.transpose());
        if let Some(proj_p) = &self.proj_p {
            scores = scores + projected_pair_scores(&q, proj_p, rp);
        }
        if let (Some(proj_s), Some(rs)) = (&self.proj_s, rs) {
            scores = scores + skeleton_pair_scores(&q, proj_s, rs);
        }
        let a = softmax(scores.div_scalar((dh as f64).sqrt()), 2);
        let o = merge_heads(a.clone().matmul(v));
        // E′_i = Σ_j a_hij r^s_ij per head, with r^s before proj_s (spec §3.3).
        let e = rs.map(|rs| skeleton_e_prime(&a, rs));
        (self.finish(o, x), e)
    }

    /// Cross-attention (facts §4.4, spec §3.4): queries from `query` `[Lq, d]`, keys and values
    /// from `memory` `[Lm, d]`, residual `residual` (the query features without E′).
    pub fn forward_cross(
        &self,
        query: Tensor<2>,
        memory: Tensor<2>,
        residual: Tensor<2>,
    ) -> Tensor<2> {
        let h = self.num_heads;
        let [_, d] = query.dims();
        let dh = d / h;
        let q = split_heads(self.proj_q.forward(query), h);
        let k = split_heads(self.proj_k.forward(memory.clone()), h);
        let v = split_heads(self.proj_v.forward(memory), h);
        let a = softmax(q.matmul(k.transpose()).div_scalar((dh as f64).sqrt()), 2);
        self.finish(merge_heads(a.matmul(v)), residual)
    }
}

/// The transformer `transformer.*` (facts §4, spec §3): structure embeddings, `in_proj`, the
/// blocks and `out_proj`.
#[derive(Module, Debug)]
pub struct Transformer {
    /// `embedding.embedding.div_term` `[d/2]`: the sinusoid frequencies ω (a buffer).
    pub div_term: Tensor<1>,
    /// `embedding.proj_d` / `embedding.proj_a` (r^p, facts §4.2).
    pub embedding: EmbeddingProjections,
    /// `skeleton_embedding.proj_d` / `.proj_a` (r^s, spec §3.2; skeleton models).
    pub skeleton_embedding: Option<EmbeddingProjections>,
    /// `in_proj` (C_c → d).
    pub in_proj: Linear,
    /// The blocks `transformer.layers.ℓ`, in order.
    pub layers: Vec<AttentionLayer>,
    /// `out_proj` (d → output_dim).
    pub out_proj: Linear,
    /// σ_d (metres).
    pub sigma_d: f32,
    /// σ_a (degrees).
    pub sigma_a: f32,
    /// Angular neighbours k.
    pub angle_k: usize,
    /// Max (else mean) reduction of the angle embeddings.
    pub reduction_max: bool,
    /// Skeleton neighbours k_s.
    pub k_s: usize,
    /// σ^s_d.
    pub skeleton_sigma_d: f32,
    /// σ^s_a (degrees).
    pub skeleton_sigma_a: f32,
}

/// Transformer outputs of one cloud.
#[derive(Debug, Clone)]
pub struct CloudTokens {
    /// `in_proj` output, `L × d`.
    pub in_proj: Tensor<2>,
    /// Output of each block, `L × d`.
    pub layers: Vec<Tensor<2>>,
    /// `out_proj` output, `L × output_dim`.
    pub feats_raw: Tensor<2>,
    /// L2-normalised features.
    pub feats: Tensor<2>,
}

/// Running state of one cloud through the blocks.
struct CloudState {
    x: Tensor<2>,
    rp: Tensor<3>,
    rs: Option<FactoredEmbedding>,
    /// E′ of the most recent self layer.
    e: Option<Tensor<2>>,
}

impl CloudState {
    /// `X + E′` (the cross-attention input, spec §3.4).
    fn with_e(&self) -> Tensor<2> {
        match &self.e {
            Some(e) => self.x.clone() + e.clone(),
            None => self.x.clone(),
        }
    }
}

impl Transformer {
    fn load(config: &ModelConfig, loader: &Loader<'_>) -> Result<Self> {
        let t = &config.transformer;
        let s = &config.skeleton;
        let d = t.hidden_dim as usize;
        let lin = |names, i, o| Linear::load(loader, T, names, i, o);
        let embedding = EmbeddingProjections {
            proj_d: lin(("embedding.proj_d.weight", "embedding.proj_d.bias"), d, d)?,
            proj_a: lin(("embedding.proj_a.weight", "embedding.proj_a.bias"), d, d)?,
        };
        let skeleton_embedding = if config.has_skeleton() {
            Some(EmbeddingProjections {
                proj_d: lin(
                    (
                        "skeleton_embedding.proj_d.weight",
                        "skeleton_embedding.proj_d.bias",
                    ),
                    d,
                    d,
                )?,
                proj_a: lin(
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
        let layers = t
            .blocks
            .as_slice()
            .iter()
            .enumerate()
            .map(|(i, &kind)| AttentionLayer::load(config, loader, i, kind))
            .collect::<Result<Vec<_>>>()?;
        Ok(Transformer {
            div_term: loader.constant(T, "embedding.embedding.div_term", [d / 2])?,
            embedding,
            skeleton_embedding,
            in_proj: lin(("in_proj.weight", "in_proj.bias"), t.input_dim as usize, d)?,
            layers,
            out_proj: lin(
                ("out_proj.weight", "out_proj.bias"),
                d,
                t.output_dim as usize,
            )?,
            sigma_d: t.sigma_d,
            sigma_a: t.sigma_a,
            angle_k: t.angle_k as usize,
            reduction_max: t.reduction_a == Reduction::Max,
            k_s: s.k_s as usize,
            skeleton_sigma_d: s.sigma_d,
            skeleton_sigma_a: s.sigma_a,
        })
    }

    /// GeoTransformer's structure embedding r^p `[L, L, d]` over `tokens` (facts §4.2, spec §3.1).
    ///
    /// # Panics
    ///
    /// With fewer than `angle_k + 1` tokens (see [`Transformer::try_structure_embedding`]).
    pub fn structure_embedding(&self, tokens: &[[f32; 3]]) -> Tensor<3> {
        self.try_structure_embedding(tokens)
            .unwrap_or_else(|e| panic!("structure embedding: {e}"))
    }

    /// [`Transformer::structure_embedding`], erroring on fewer than `angle_k + 1` tokens.
    pub fn try_structure_embedding(&self, tokens: &[[f32; 3]]) -> Result<Tensor<3>> {
        let k = self.angle_k;
        let (dist, angles) = embedding::geometric_scalars(tokens, k, self.sigma_d, self.sigma_a)?;
        let reduce = if self.reduction_max {
            Reduce::Max
        } else {
            Reduce::Mean
        };
        self.embedding
            .embed(tokens.len(), dist, (angles, k), reduce, &self.div_term)
    }

    /// The skeleton-aware embedding r^s `[L, L, d]` (spec §3.2) of tokens `[P̂; S]` whose first
    /// `n` are superpoints, materialised; `None` without the skeleton branch.
    pub fn skeleton_structure_embedding(
        &self,
        tokens: &[[f32; 3]],
        n: usize,
    ) -> Result<Option<Tensor<3>>> {
        Ok(self.skeleton_pairs(tokens, n)?.map(|rs| rs.materialise()))
    }

    /// r^s (spec §3.2) in the factored form the self layers use; `None` without the skeleton
    /// branch.
    pub fn skeleton_pairs(
        &self,
        tokens: &[[f32; 3]],
        n: usize,
    ) -> Result<Option<FactoredEmbedding>> {
        let Some(proj) = &self.skeleton_embedding else {
            return Ok(None);
        };
        let (dist, angles) = embedding::skeleton_scalars(
            tokens,
            n,
            self.k_s,
            self.skeleton_sigma_d,
            self.skeleton_sigma_a,
        )?;
        Ok(Some(FactoredEmbedding::encode(
            proj,
            tokens.len(),
            dist,
            (angles, self.k_s),
            &self.div_term,
        )?))
    }

    /// Runs the blocks on both clouds (facts §4.1, spec §3): `feats` are the `[L, C_c]` token
    /// features `[F̂; F̂_s]`, `n` the superpoint count of each cloud (the rest of the tokens are
    /// skeleton points, in order).
    pub fn forward(
        &self,
        clouds: [(&[[f32; 3]], Tensor<2>, usize); 2],
    ) -> Result<[CloudTokens; 2]> {
        let mut in_proj = Vec::with_capacity(2);
        let mut states = Vec::with_capacity(2);
        for (tokens, feats, n) in clouds {
            let x = self.in_proj.forward(feats);
            in_proj.push(x.clone());
            states.push(CloudState {
                x,
                rp: self.try_structure_embedding(tokens)?,
                rs: self.skeleton_pairs(tokens, n)?,
                e: None,
            });
        }
        let mut layers = [Vec::new(), Vec::new()];
        for layer in &self.layers {
            if layer.cross {
                // Sequential: ref first, then src against the updated ref (facts §8 item 20).
                let (q, m) = (states[0].with_e(), states[1].with_e());
                states[0].x = layer.forward_cross(q, m, states[0].x.clone());
                let (q, m) = (states[1].with_e(), states[0].with_e());
                states[1].x = layer.forward_cross(q, m, states[1].x.clone());
            } else {
                for s in states.iter_mut() {
                    let (x, e) = layer.forward_self(s.x.clone(), &s.rp, s.rs.as_ref());
                    s.x = x;
                    if e.is_some() {
                        s.e = e;
                    }
                }
            }
            for (out, s) in layers.iter_mut().zip(&states) {
                out.push(s.x.clone());
            }
        }
        let mut outputs =
            in_proj
                .into_iter()
                .zip(layers)
                .zip(states)
                .map(|((in_proj, layers), s)| {
                    let feats_raw = self.out_proj.forward(s.x);
                    let norm = feats_raw
                        .clone()
                        .square()
                        .sum_dim(1)
                        .sqrt()
                        .clamp_min(1e-12);
                    CloudTokens {
                        in_proj,
                        layers,
                        feats: feats_raw.clone() / norm,
                        feats_raw,
                    }
                });
        let r = outputs.next().expect("two clouds");
        let s = outputs.next().expect("two clouds");
        Ok([r, s])
    }
}

/// SEM and the transformer: the coarse part of the network (spec §1 steps 3–4).
#[derive(Module, Debug)]
pub struct CoarseHead {
    /// SEM (skeleton models only).
    pub sem: Option<Sem>,
    /// The transformer.
    pub transformer: Transformer,
}

/// Coarse outputs of both clouds.
#[derive(Debug, Clone)]
pub struct CoarseOutput {
    /// Reference cloud.
    pub ref_: CloudCoarse,
    /// Source cloud.
    pub src: CloudCoarse,
}

/// Coarse outputs of one cloud.
#[derive(Debug, Clone)]
pub struct CloudCoarse {
    /// SEM outputs (skeleton models).
    pub skeleton: Option<SemOutput>,
    /// Token positions Y = [P̂; S].
    pub tokens: Vec<[f32; 3]>,
    /// `in_proj` output `[L, d]`.
    pub in_proj: Tensor<2>,
    /// Output of every block `[L, d]`, in block order.
    pub layers: Vec<Tensor<2>>,
    /// `out_proj` output `[L, output_dim]`.
    pub feats_raw: Tensor<2>,
    /// Row-wise L2-normalised `feats_raw` (facts §8 item 27): the first n rows are H, the last
    /// N_s rows H_s.
    pub feats: Tensor<2>,
}

impl CloudCoarse {
    /// Superpoint count n.
    pub fn num_superpoints(&self) -> usize {
        self.tokens.len() - self.skeleton.as_ref().map_or(0, |s| s.radii.dims()[0])
    }
}

impl CoarseHead {
    /// Loads `sem.*` (skeleton models) and `transformer.*` of `config` strictly from `state`
    /// onto `device` (trainable there on an autodiff device).
    pub fn load(config: &ModelConfig, state: &StateDict, device: &Device) -> Result<Self> {
        config.validate().map_err(ReferenceError::Config)?;
        let loader = Loader { state, device };
        let sem = if config.has_skeleton() {
            Some(Sem::load(config, &loader)?)
        } else {
            None
        };
        Ok(CoarseHead {
            sem,
            transformer: Transformer::load(config, &loader)?,
        })
    }

    /// Runs SEM and the transformer on ref/src superpoints (host) with their coarse features
    /// `[n, C_c]` (spec §1 steps 3–4). Errors, without panicking, when a cloud has fewer than
    /// `angle_k + 1` superpoints, fewer than N_s (skeleton models) or mismatched shapes.
    pub fn forward(
        &self,
        ref_points: &[[f32; 3]],
        ref_feats: Tensor<2>,
        src_points: &[[f32; 3]],
        src_feats: Tensor<2>,
    ) -> Result<CoarseOutput> {
        let t = &self.transformer;
        let c_in = t.in_proj.weight.dims()[1];
        let mut skeletons = Vec::with_capacity(2);
        let mut tokens = Vec::with_capacity(2);
        let mut feats = Vec::with_capacity(2);
        for (name, points, f) in [
            ("ref", ref_points, ref_feats),
            ("src", src_points, src_feats),
        ] {
            let [n, c] = f.dims();
            let input = |msg: String| ReferenceError::Input(format!("{name}: {msg}"));
            if points.len() != n || c != c_in {
                return Err(input(format!(
                    "{} superpoints with features {n}×{c}, expected {}×{c_in}",
                    points.len(),
                    points.len()
                )));
            }
            if n < t.angle_k + 1 {
                return Err(input(format!(
                    "{n} superpoints, fewer than angle_k + 1 = {}",
                    t.angle_k + 1
                )));
            }
            if let Some(sem) = &self.sem
                && n < sem.num_skeleton()
            {
                return Err(input(format!(
                    "{n} superpoints, fewer than N_s = {} skeleton points",
                    sem.num_skeleton()
                )));
            }
            let mut y = points.to_vec();
            let (skeleton, x) = match &self.sem {
                Some(sem) => {
                    let out = sem.forward(points, f.clone())?;
                    let s = out
                        .points
                        .clone()
                        .try_into_vec_as::<f32>()
                        .map_err(|e| ReferenceError::Read(format!("skeleton points: {e:?}")))?;
                    y.extend(s.chunks_exact(3).map(|p| [p[0], p[1], p[2]]));
                    let x = Tensor::cat(vec![f, out.feats.clone()], 0);
                    (Some(out), x)
                }
                None => (None, f),
            };
            skeletons.push(skeleton);
            tokens.push(y);
            feats.push((x, points.len()));
        }
        let mut feats = feats.into_iter();
        let (fr, nr) = feats.next().expect("two clouds");
        let (fs, ns) = feats.next().expect("two clouds");
        let [r, s] = t.forward([(&tokens[0], fr, nr), (&tokens[1], fs, ns)])?;
        let mut skeletons = skeletons.into_iter();
        let mut tokens = tokens.into_iter();
        let mut cloud = |out: CloudTokens| CloudCoarse {
            skeleton: skeletons.next().flatten(),
            tokens: tokens.next().unwrap_or_default(),
            in_proj: out.in_proj,
            layers: out.layers,
            feats_raw: out.feats_raw,
            feats: out.feats,
        };
        Ok(CoarseOutput {
            ref_: cloud(r),
            src: cloud(s),
        })
    }
}

#[cfg(test)]
mod tests {
    use burn::module::Param;
    use burn::tensor::{Distribution, Tensor};
    use speal_testkit::{Tol, assert_close};

    use super::super::blocks::Linear;
    use super::super::embedding::FactoredEmbedding;
    use super::super::embedding::{EmbeddingProjections, Reduce};
    use super::super::plain_device;
    use super::{
        merge_heads, pair_linear, pair_scores, projected_pair_scores, skeleton_e_prime,
        skeleton_pair_scores, split_pair_heads,
    };

    fn random<const D: usize>(shape: [usize; D]) -> Tensor<D> {
        Tensor::random(shape, Distribution::Uniform(-1.0, 1.0), &plain_device())
    }

    fn linear(d: usize) -> Linear {
        Linear {
            weight: Param::from_tensor(random([d, d]).div_scalar((d as f32).sqrt())),
            bias: Param::from_tensor(random([d])),
        }
    }

    /// `got` within `t` of `want` at the scale of `want`'s largest entry (the bound of a
    /// sum reordered: absolute, in units of the operands); returns that scale.
    fn assert_near<const D: usize>(name: &str, got: Tensor<D>, want: Tensor<D>, t: f64) -> f32 {
        let scale = want.clone().abs().max().into_scalar::<f32>();
        let values = |x: Tensor<D>| x.into_data().try_into_vec::<f32>().unwrap();
        let tol = Tol {
            t,
            floor: f64::from(scale),
        };
        assert_close(name, &values(got), &values(want), tol);
        scale
    }

    /// The folded pair scores equal the literal projection of every pair embedding.
    #[test]
    fn projected_pair_scores_match_the_literal_projection() {
        let (h, l, m, d) = (4, 23, 19, 32);
        let lin = linear(d);
        let q = random([h, l, d / h]);
        let r = random([l, m, d]);
        let literal = pair_scores(&q, split_pair_heads(pair_linear(&lin, r.clone()), h));
        let folded = projected_pair_scores(&q, &lin, &r);
        assert_eq!(folded.dims(), [h, l, m]);
        let scale = assert_near("folded pair scores", folded, literal, 1e-5);
        assert!(scale > 0.5, "degenerate problem");
    }

    /// The host encoding equals the tensor chain it replaced (`x ω`, `sin`, `cos`, `stack`,
    /// and the mean over groups of k) to within 2·10⁻⁷ (its polynomial `sin_cos`).
    #[test]
    fn host_sinusoidal_matches_the_tensor_chain() {
        let (n, k, d) = (300, 3, 64);
        let half = d / 2;
        let div_term = random([half]).abs();
        let x: Vec<f32> = (0..n * k).map(|i| (i as f32 * 0.37).sin() * 30.0).collect();
        let device = plain_device();
        let xt = Tensor::<1>::from_floats(&x[..], &device);
        let omegas = xt.reshape([n * k, 1]) * div_term.clone().reshape([1, half]);
        let literal: Tensor<2> =
            Tensor::stack::<3>(vec![omegas.clone().sin(), omegas.cos()], 2).reshape([n * k, d]);
        let host = super::super::embedding::sinusoidal(&x, 1, &div_term).unwrap();
        let plain = |x: Tensor<2>| x.into_data().try_into_vec::<f32>().unwrap();
        let w = assert_close(
            "plain",
            &plain(host),
            &plain(literal.clone()),
            Tol::scaled(2e-6),
        );
        println!("plain: worst {w:e}");
        let mean = literal.reshape([n, k, d]).mean_dim(1).reshape([n, d]);
        let host = super::super::embedding::sinusoidal(&x, k, &div_term).unwrap();
        let w = assert_close("mean", &plain(host), &plain(mean), Tol::scaled(2e-6));
        println!("mean of {k}: worst {w:e}");
    }

    /// The mean-reduced embedding projects the mean encoding once, as the mean of the k
    /// projections.
    #[test]
    fn mean_reduction_before_projection_matches_the_literal_embedding() {
        let (l, k, d) = (9, 3, 16);
        let proj = EmbeddingProjections {
            proj_d: linear(d),
            proj_a: linear(d),
        };
        let div_term = random([d / 2]).abs();
        let dist: Vec<f32> = (0..l * l).map(|i| (i as f32 * 0.37).sin() * 3.0).collect();
        let angles: Vec<f32> = (0..l * l * k).map(|i| (i as f32 * 0.11).cos()).collect();
        let sin = |x: &[f32]| super::super::embedding::sinusoidal(x, 1, &div_term).unwrap();
        let literal = proj.proj_d.forward(sin(&dist))
            + proj
                .proj_a
                .forward(sin(&angles))
                .reshape([l * l, k, d])
                .mean_dim(1)
                .reshape([l * l, d]);
        let folded = proj
            .embed(l, dist, (angles, k), Reduce::Mean, &div_term)
            .unwrap();
        let scale = assert_near("mean embedding", folded.reshape([l * l, d]), literal, 1e-5);
        assert!(scale > 0.5, "degenerate problem");
    }

    /// The factored r^s terms of a self layer (its scores through `proj_s`, and E′) equal the
    /// literal ones computed on the materialised r^s.
    #[test]
    fn factored_skeleton_terms_match_the_literal_embedding() {
        let (h, l, d) = (4, 21, 32);
        let rs = FactoredEmbedding {
            pe_d: random([l, l, d]),
            pe_a: random([l, l, d]),
            proj: EmbeddingProjections {
                proj_d: linear(d),
                proj_a: linear(d),
            },
        };
        let proj_s = linear(d);
        let q = random([h, l, d / h]);
        let literal_r = rs.materialise();
        let literal = pair_scores(
            &q,
            split_pair_heads(pair_linear(&proj_s, literal_r.clone()), h),
        );
        let factored = skeleton_pair_scores(&q, &proj_s, &rs);
        let scale = assert_near("scores", factored, literal, 1e-5);
        assert!(scale > 0.5, "degenerate problem");

        let a = burn::tensor::activation::softmax(random([h, l, l]).mul_scalar(3.0), 2);
        let r = split_pair_heads(literal_r, h);
        let literal_e =
            merge_heads(
                a.clone()
                    .reshape([h, l, 1, l])
                    .matmul(r)
                    .reshape([h, l, d / h]),
            );
        let scale = assert_near("E′", skeleton_e_prime(&a, &rs), literal_e, 1e-5);
        assert!(scale > 0.5, "degenerate problem");
    }
}
