//! Structure embeddings of the transformer: GeoTransformer's geometric structure embedding r^p
//! (facts §4.2, spec §3.1) and SPEAL's skeleton-aware embedding r^s (spec §3.2).
//!
//! The discrete choices and the geometric scalars (distances, angles) are computed on the host
//! with [`speal_core::transformer::geometry`], the helpers the engine uses; the sinusoidal
//! encoding, the projections and the reductions are burn tensor ops.

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use speal_core::transformer::geometry;

use super::blocks::Linear;
use super::{ReferenceError, Result};

/// The two projections of a structure embedding: `proj_d` (distance part) and `proj_a` (angle
/// part), both Linear(d → d).
#[derive(Module, Debug)]
pub struct EmbeddingProjections {
    /// `proj_d`.
    pub proj_d: Linear,
    /// `proj_a`.
    pub proj_a: Linear,
}

/// Sinusoidal encoding PE (facts §4.2, §8 item 21): `x` `[N]` → `[N, d]` with
/// `PE(x)[2i] = sin(x ω_i)`, `PE(x)[2i+1] = cos(x ω_i)`, ω = `div_term` `[d/2]`.
pub fn sinusoidal(x: Tensor<1>, div_term: &Tensor<1>) -> Tensor<2> {
    let [n] = x.dims();
    let [half] = div_term.dims();
    let omegas = x.reshape([n, 1]) * div_term.clone().reshape([1, half]);
    let pairs: Tensor<3> = Tensor::stack(vec![omegas.clone().sin(), omegas.cos()], 2);
    pairs.reshape([n, 2 * half])
}

/// How the angle embeddings of one pair are reduced.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Reduce {
    Max,
    Mean,
}

impl EmbeddingProjections {
    /// `proj_d(PE(dist)) + reduce_m proj_a(PE(angles_m))` for `L × L` pairs: `dist` holds
    /// `L·L` values, `angles` `L·L·k` (pair-major), bias before the reduction (facts §8 item 24).
    pub(crate) fn embed(
        &self,
        l: usize,
        dist: Vec<f32>,
        (angles, k): (Vec<f32>, usize),
        reduce: Reduce,
        div_term: &Tensor<1>,
    ) -> Tensor<3> {
        let device = div_term.device();
        let pairs = l * l;
        let upload = |v: Vec<f32>| {
            let n = v.len();
            Tensor::<1>::from_data(TensorData::new(v, [n]), &device)
        };
        let d_part = self.proj_d.forward(sinusoidal(upload(dist), div_term));
        let [_, d] = d_part.dims();
        let pe = sinusoidal(upload(angles), div_term);
        let a_part = match reduce {
            Reduce::Max => self
                .proj_a
                .forward(pe)
                .reshape([pairs, k, d])
                .max_dim(1)
                .reshape([pairs, d]),
            // The mean commutes with the affine map: one projection per pair, not k.
            Reduce::Mean => self
                .proj_a
                .forward(pe.reshape([pairs, k, d]).mean_dim(1).reshape([pairs, d])),
        };
        (d_part + a_part).reshape([l, l, d])
    }
}

/// A mean-reduced structure embedding in factored form (spec §3.2): the encodings
/// `PE(ρ_ij)` and `mean_m PE(θ_ijm)` `[L, L, d]`, which are constants (no gradient reaches
/// them), and the projections, so that `r_ij = proj_d(PE(ρ_ij)) + proj_a(mean_m PE(θ_ijm))`
/// (the bias of both inside) need not be materialised: an attention layer folds its own
/// projection and these two into its queries, and E′ into its attention weights.
#[derive(Debug, Clone)]
pub struct FactoredEmbedding {
    /// `PE(ρ_ij)` `[L, L, d]`.
    pub pe_d: Tensor<3>,
    /// `mean_m PE(θ_ijm)` `[L, L, d]`.
    pub pe_a: Tensor<3>,
    /// `proj_d` and `proj_a`.
    pub proj: EmbeddingProjections,
}

impl FactoredEmbedding {
    /// Encodes `dist` (`L·L`) and `angles` (`L·L·k`, pair-major) for `proj`.
    pub(crate) fn encode(
        proj: &EmbeddingProjections,
        l: usize,
        dist: Vec<f32>,
        (angles, k): (Vec<f32>, usize),
        div_term: &Tensor<1>,
    ) -> Self {
        let device = div_term.device();
        let upload = |v: Vec<f32>| {
            let n = v.len();
            Tensor::<1>::from_data(TensorData::new(v, [n]), &device)
        };
        let pe_d = sinusoidal(upload(dist), div_term);
        let [_, d] = pe_d.dims();
        let pe_a = sinusoidal(upload(angles), div_term)
            .reshape([l * l, k, d])
            .mean_dim(1);
        FactoredEmbedding {
            pe_d: pe_d.reshape([l, l, d]),
            pe_a: pe_a.reshape([l, l, d]),
            proj: proj.clone(),
        }
    }

    /// The literal embedding `r` `[L, L, d]`.
    pub fn materialise(&self) -> Tensor<3> {
        let [l, m, d] = self.pe_d.dims();
        let flat = |t: &Tensor<3>| t.clone().reshape([l * m, d]);
        (self.proj.proj_d.forward(flat(&self.pe_d)) + self.proj.proj_a.forward(flat(&self.pe_a)))
            .reshape([l, m, d])
    }
}

/// Geometric scalars of r^p over `points` (facts §4.2): `ρ_ij = D_ij / σ_d` with the expanded
/// distance (`L·L`), and `θ_ijm = α_ijm · factor_a` over the `k` angular neighbours of `i`
/// (`L·L·k`, index `(i·L + j)·k + m`). Errors when there are fewer than `k + 1` points.
pub(crate) fn geometric_scalars(
    points: &[[f32; 3]],
    k: usize,
    sigma_d: f32,
    sigma_a: f32,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let l = points.len();
    if l < k + 1 {
        return Err(ReferenceError::Input(format!(
            "{l} tokens, the angular embedding needs at least angle_k + 1 = {}",
            k + 1
        )));
    }
    let mut sq = vec![0f32; l];
    geometry::sq_norms(points, &mut sq);
    let mut dist = Vec::with_capacity(l * l);
    for (i, p) in points.iter().enumerate() {
        for (j, q) in points.iter().enumerate() {
            dist.push(geometry::expanded_distance(p, q, sq[i], sq[j]) / sigma_d);
        }
    }
    let factor = geometry::angle_factor(sigma_a);
    let mut knn = vec![0u32; k];
    let (mut idx, mut keys) = (vec![0u32; k + 1], vec![0f32; k + 1]);
    let mut angles = Vec::with_capacity(l * l * k);
    for (i, p) in points.iter().enumerate() {
        if !geometry::angle_neighbors(points, &sq, i, &mut knn, (&mut idx, &mut keys)) {
            return Err(ReferenceError::Input(format!(
                "token {i}: fewer than {k} angular neighbours"
            )));
        }
        let refs: Vec<[f32; 3]> = knn
            .iter()
            .map(|&m| geometry::sub(&points[m as usize], p))
            .collect();
        for q in points {
            let anchor = geometry::sub(q, p);
            for r in &refs {
                angles.push(geometry::angle(r, &anchor) * factor);
            }
        }
    }
    Ok((dist, angles))
}

/// Geometric scalars of r^s (spec §3.2) for tokens `[P̂; S]` (`skeleton` = `tokens[n..]`):
/// `(ρ_i − ρ_j) / σ^s_d` (`L·L`, query i, key j) and, for the `k_s` skeleton neighbours s_x of
/// the key j, `angle(s_x − y_j, y_i − y_j) · factor(σ^s_a)` (`L·L·k_s`).
pub(crate) fn skeleton_scalars(
    tokens: &[[f32; 3]],
    n: usize,
    k_s: usize,
    sigma_d: f32,
    sigma_a: f32,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let l = tokens.len();
    let skeleton = &tokens[n.min(l)..];
    let mut rho = Vec::with_capacity(l);
    let mut neighbours: Vec<Vec<[f32; 3]>> = Vec::with_capacity(l);
    let (mut idx, mut keys) = (vec![0u32; k_s], vec![0f32; k_s]);
    for (j, y) in tokens.iter().enumerate() {
        let exclude = j.checked_sub(n);
        let r = geometry::skeleton_neighbors(y, skeleton, exclude, &mut idx, &mut keys)
            .ok_or_else(|| {
                ReferenceError::Input(format!(
                    "token {j}: fewer than k_s = {k_s} skeleton neighbours among {}",
                    skeleton.len()
                ))
            })?;
        rho.push(r);
        neighbours.push(
            idx.iter()
                .map(|&x| geometry::sub(&skeleton[x as usize], y))
                .collect(),
        );
    }
    let mut dist = Vec::with_capacity(l * l);
    for &ri in &rho {
        for &rj in &rho {
            dist.push((ri - rj) / sigma_d);
        }
    }
    let factor = geometry::angle_factor(sigma_a);
    let mut angles = Vec::with_capacity(l * l * k_s);
    for yi in tokens {
        for (yj, refs) in tokens.iter().zip(&neighbours) {
            let anchor = geometry::sub(yi, yj);
            for r in refs {
                angles.push(geometry::angle(r, &anchor) * factor);
            }
        }
    }
    Ok((dist, angles))
}

/// `[L, 3]` of host points on `device`.
pub(crate) fn points_tensor(points: &[[f32; 3]], device: &Device) -> Tensor<2> {
    let flat: Vec<f32> = points.iter().flatten().copied().collect();
    Tensor::from_data(TensorData::new(flat, [points.len(), 3]), device)
}
