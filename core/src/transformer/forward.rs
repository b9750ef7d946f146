//! The transformer forward pass over both clouds (facts §4.1, spec §3): tokens, `in_proj`,
//! the blocks (self layers per cloud, sequential cross layers), `out_proj` and the L2
//! normalisation.

use crate::arena::{Capacity, Carver};
use crate::config::{BlockKind, ModelConfig};
use crate::error::{CloudId, Error, Resource, Result, Shortage};
use crate::input::Point;
use crate::linalg::dense::linear;
use crate::nn::l2_normalise_rows;
use crate::skeleton::Skeleton;
use crate::transformer::attention::{AttentionBuffers, Dims, cross_layer, self_layer};
use crate::transformer::embedding::{
    Embedder, EmbedderBuffers, EmbeddingMode, ExactBuffers, GeometryBuffers, TokenGeometry,
    widen_div_term,
};
use crate::transformer::params::TransformerWeights;
use crate::transformer::plan;

/// The coarse input of one cloud: superpoints `P̂` and their backbone features `F̂`
/// (`n × C_c`, row-major).
#[derive(Debug, Clone, Copy)]
pub struct CloudInput<'i> {
    /// Superpoints (the coarsest pyramid level of the cloud).
    pub points: &'i [Point],
    /// Coarse backbone features.
    pub feats: &'i [f32],
}

/// What [`forward`] shows its observer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Observed {
    /// `in_proj` output (`L × d`).
    InProj,
    /// Output of block `i` (`L × d`).
    Layer(u8),
    /// `out_proj` output before the L2 normalisation (`L × output_dim`).
    OutProj,
}

/// Transformer output of one cloud, borrowed from the workspace.
#[derive(Debug, Clone, Copy)]
pub struct CloudFeatures<'w> {
    /// Token positions `[P̂; S]`.
    pub tokens: &'w [Point],
    /// Number of superpoints (the first tokens); the rest are skeleton points.
    pub superpoints: usize,
    /// L2-normalised features, `L × output_dim`: superpoint features `H` then skeletal
    /// features `H_s` (spec §3.5).
    pub feats: &'w [f32],
}

/// Checks one cloud's superpoints against the model and the capacity (facts §8 item 44,
/// spec §2): at least `angle_k + 1` and at least `N_s`, at most the capacity, finite.
pub fn check_superpoints(
    config: &ModelConfig,
    cap: &Capacity,
    cloud: CloudId,
    input: &CloudInput<'_>,
) -> Result<()> {
    let n = input.points.len();
    let needed =
        (config.transformer.angle_k as usize + 1).max(config.skeleton.num_skeleton as usize);
    if n < needed {
        return Err(Error::TooFewPoints {
            cloud,
            what: Shortage::Superpoints,
            needed: needed as u32,
            found: n as u32,
        });
    }
    let capacity = cap.superpoints(config) as usize;
    if n > capacity {
        return Err(Error::CapacityExceeded {
            what: Resource::Superpoints,
            needed: n as u64,
            capacity: capacity as u64,
        });
    }
    if input.feats.len() != n * config.coarse_channels() {
        return Err(Error::Internal);
    }
    if let Some(index) = input
        .points
        .iter()
        .position(|p| !p.iter().all(|v| v.is_finite()))
    {
        return Err(Error::NonFiniteCoordinate {
            cloud,
            index: index as u32,
        });
    }
    Ok(())
}

/// Runs the transformer on both clouds (`[ref, src]`), with their skeletons for skeleton
/// models. Takes the regions of [`plan::region`] from `carver`; `observe` sees every
/// intermediate of [`Observed`].
#[allow(clippy::too_many_arguments)]
pub fn forward<'w>(
    config: &ModelConfig,
    cap: &Capacity,
    weights: &TransformerWeights<'_>,
    mode: EmbeddingMode,
    clouds: [CloudInput<'_>; 2],
    skeletons: Option<&[Skeleton<'_>; 2]>,
    carver: &mut Carver<'w>,
    mut observe: impl FnMut(Observed, CloudId, &[f32], usize),
) -> Result<[CloudFeatures<'w>; 2]> {
    let ids = [CloudId::Ref, CloudId::Src];
    for (id, c) in ids.iter().zip(&clouds) {
        check_superpoints(config, cap, *id, c)?;
    }
    let ns = config.skeleton.num_skeleton as usize;
    if config.has_skeleton() != skeletons.is_some() {
        return Err(Error::Internal);
    }
    let t = &config.transformer;
    let dims = Dims {
        d: t.hidden_dim as usize,
        heads: t.num_heads as usize,
    };
    let d = dims.d;
    let out_dim = t.output_dim as usize;
    let c_in = t.input_dim as usize;
    let lcap = plan::tokens(config, cap);
    let mut next = 0usize;
    let mut take_f32 = |carver: &mut Carver<'w>| -> Result<&'w mut [f32]> {
        let r = plan::region(config, cap, next).ok_or(Error::Internal)?;
        next += 1;
        carver.take::<f32>(r.bytes / 4)
    };
    let tokens_buf = take_f32(carver)?;
    let x_buf = take_f32(carver)?;
    let pos_buf = take_f32(carver)?;
    let mut ab = AttentionBuffers {
        q: take_f32(carver)?,
        k: take_f32(carver)?,
        v: take_f32(carver)?,
        attn: take_f32(carver)?,
        z: take_f32(carver)?,
        hidden: take_f32(carver)?,
        row_embedding: take_f32(carver)?,
        row_skeleton: take_f32(carver)?,
        scores: take_f32(carver)?,
        fold: take_f32(carver)?,
        layer_weights: take_f32(carver)?,
        skel_fold: take_f32(carver)?,
        skel_z: take_f32(carver)?,
        skel_tables: take_f32(carver)?,
        skel_basis: &mut [],
        dist_fold: &mut [],
        dist_row: &mut [],
        pack: &mut [],
    };
    let skel_angle_basis = take_f32(carver)?;
    ab.skel_basis = take_f32(carver)?;
    let dist_basis = take_f32(carver)?;
    ab.dist_fold = take_f32(carver)?;
    ab.dist_row = take_f32(carver)?;
    let sq = take_f32(carver)?;
    let angle_knn: &'w mut [u32] = bytemuck::cast_slice_mut(take_f32(carver)?);
    let skel_knn: &'w mut [u32] = bytemuck::cast_slice_mut(take_f32(carver)?);
    let rho = take_f32(carver)?;
    let rho_pe = take_f32(carver)?;
    let rho_basis = take_f32(carver)?;
    let rho_nodes = take_f32(carver)?;
    let lanes = take_f32(carver)?;
    let sel_idx: &'w mut [u32] = bytemuck::cast_slice_mut(take_f32(carver)?);
    let sel_keys = take_f32(carver)?;
    let div_term: &'w [f32] = widen_div_term(weights, d, take_f32(carver)?)?;
    let tables = take_f32(carver)?;
    let scalars = take_f32(carver)?;
    let (cells, fractions) = {
        let c = take_f32(carver)?;
        let (k, f) = c.split_at_mut(c.len() / 2);
        (bytemuck::cast_slice_mut::<f32, u32>(k), f)
    };
    let exact = ExactBuffers {
        pe: take_f32(carver)?,
        proj: take_f32(carver)?,
        acc: take_f32(carver)?,
    };
    let pack = take_f32(carver)?;
    let feats_buf = take_f32(carver)?;

    // Tokens Y = [P̂; S] and X = in_proj([F̂; F̂_s]).
    let (tok_ref, tok_src) = tokens_buf.split_at_mut(lcap * 3);
    let (x_ref, x_src) = x_buf.split_at_mut(lcap * d);
    let mut lens = [0usize; 2];
    let mut tok_views: heapless::Vec<&'w [Point], 2> = heapless::Vec::new();
    for (c, ((tok, x), len)) in [(tok_ref, &mut *x_ref), (tok_src, &mut *x_src)]
        .into_iter()
        .zip(lens.iter_mut())
        .enumerate()
    {
        let input = &clouds[c];
        let n = input.points.len();
        let l = n + ns;
        *len = l;
        let tok: &'w mut [Point] = bytemuck::cast_slice_mut(&mut tok[..l * 3]);
        tok[..n].copy_from_slice(input.points);
        linear(
            input.feats,
            n,
            c_in,
            &weights.in_proj.weight,
            &weights.in_proj.bias,
            d,
            &mut x[..n * d],
            pack,
        )?;
        if let Some(sk) = skeletons {
            let sk = &sk[c];
            if sk.points.len() != ns || sk.feats.len() != ns * c_in {
                return Err(Error::Internal);
            }
            tok[n..].copy_from_slice(sk.points);
            linear(
                sk.feats,
                ns,
                c_in,
                &weights.in_proj.weight,
                &weights.in_proj.bias,
                d,
                &mut x[n * d..l * d],
                pack,
            )?;
        }
        observe(Observed::InProj, ids[c], &x[..l * d], d);
        tok_views.push(tok).map_err(|_| Error::Internal)?;
    }

    // Geometry of both clouds, then the embedder (tables span both).
    let k = t.angle_k as usize;
    let ks = if config.has_skeleton() {
        config.skeleton.k_s as usize
    } else {
        0
    };
    let (sq_r, sq_s) = sq.split_at_mut(lcap);
    let (ak_r, ak_s) = angle_knn.split_at_mut(lcap * k);
    let (sk_r, sk_s) = skel_knn.split_at_mut(lcap * ks);
    let (rho_r, rho_s) = rho.split_at_mut(lcap);
    let (pe_r, pe_s) = rho_pe.split_at_mut(rho_pe.len() / 2);
    let (rb_r, rb_s) = rho_basis.split_at_mut(rho_basis.len() / 2);
    let (rn_r, rn_s) = rho_nodes.split_at_mut(rho_nodes.len() / 2);
    let (ln_r, ln_s) = lanes.split_at_mut(lanes.len() / 2);
    let mut geo_ref = TokenGeometry::build(
        config,
        tok_views[0],
        clouds[0].points.len(),
        div_term,
        GeometryBuffers {
            sq: sq_r,
            angle_knn: ak_r,
            skel_knn: sk_r,
            rho: rho_r,
            rho_pe: pe_r,
            lanes: ln_r,
        },
        (&mut *sel_idx, &mut *sel_keys),
    )?;
    let mut geo_src = TokenGeometry::build(
        config,
        tok_views[1],
        clouds[1].points.len(),
        div_term,
        GeometryBuffers {
            sq: sq_s,
            angle_knn: ak_s,
            skel_knn: sk_s,
            rho: rho_s,
            rho_pe: pe_s,
            lanes: ln_s,
        },
        (sel_idx, sel_keys),
    )?;
    geo_ref.factor_rho(config, div_term, rb_r, rn_r)?;
    geo_src.factor_rho(config, div_term, rb_s, rn_s)?;
    let (pack_emb, pack_att) = pack.split_at_mut(pack.len() / 2);
    let mut emb = Embedder::new(
        config,
        mode,
        weights,
        [&geo_ref, &geo_src],
        EmbedderBuffers {
            div_term,
            tables,
            scalars,
            cells,
            fractions,
            exact,
            pack: pack_emb,
        },
    )?;
    emb.factor_skeleton_angles(skel_angle_basis)?;
    emb.factor_distances(dist_basis)?;
    ab.pack = pack_att;

    // Blocks.
    let (e_ref, e_src) = pos_buf.split_at_mut(pos_buf.len() / 2);
    let skel = config.has_skeleton();
    let [l_ref, l_src] = lens;
    for (i, (layer, kind)) in weights.layers.iter().zip(t.blocks.as_slice()).enumerate() {
        match kind {
            BlockKind::SelfAttention => {
                let er = if skel { Some(&mut *e_ref) } else { None };
                self_layer(layer, dims, x_ref, er, &geo_ref, &mut emb, &mut ab)?;
                let es = if skel { Some(&mut *e_src) } else { None };
                self_layer(layer, dims, x_src, es, &geo_src, &mut emb, &mut ab)?;
            }
            BlockKind::CrossAttention => {
                let (er, es) = if skel {
                    (Some(&e_ref[..]), Some(&e_src[..]))
                } else {
                    (None, None)
                };
                cross_layer(layer, dims, l_ref, x_ref, er, l_src, x_src, es, &mut ab)?;
                cross_layer(layer, dims, l_src, x_src, es, l_ref, x_ref, er, &mut ab)?;
            }
        }
        observe(
            Observed::Layer(i as u8),
            CloudId::Ref,
            &x_ref[..l_ref * d],
            d,
        );
        observe(
            Observed::Layer(i as u8),
            CloudId::Src,
            &x_src[..l_src * d],
            d,
        );
    }

    // out_proj and L2 normalisation.
    let (f_ref, f_src) = feats_buf.split_at_mut(lcap * out_dim);
    let mut outs: heapless::Vec<CloudFeatures<'w>, 2> = heapless::Vec::new();
    for (c, (x, f)) in [(&x_ref[..], f_ref), (&x_src[..], f_src)]
        .into_iter()
        .enumerate()
    {
        let l = lens[c];
        let f = &mut f[..l * out_dim];
        linear(
            &x[..l * d],
            l,
            d,
            &weights.out_proj.weight,
            &weights.out_proj.bias,
            out_dim,
            f,
            ab.pack,
        )?;
        observe(Observed::OutProj, ids[c], f, out_dim);
        l2_normalise_rows(f, out_dim);
        outs.push(CloudFeatures {
            tokens: tok_views[c],
            superpoints: clouds[c].points.len(),
            feats: f,
        })
        .map_err(|_| Error::Internal)?;
    }
    let b = outs.pop().ok_or(Error::Internal)?;
    let a = outs.pop().ok_or(Error::Internal)?;
    Ok([a, b])
}
