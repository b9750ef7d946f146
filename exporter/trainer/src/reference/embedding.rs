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

/// Sinusoidal encoding PE (facts §4.2, §8 item 21) of host values, averaged over consecutive
/// groups of `group`: `x` `[G·group]` → `[G, d]` with
/// `out[g][2i] = mean_m sin(x_{g·group+m} ω_i)`, `out[g][2i+1] = mean_m cos(x_{g·group+m} ω_i)`,
/// ω = `div_term` `[d/2]` (`group` 1: the plain encoding). The encodings are constants of a
/// training step (no gradient reaches them), so they are computed in one host pass and
/// uploaded once, instead of as a chain of `[G·group, d]` tensor operations; sine and cosine come
/// from a vectorisable polynomial ([`sin_cos`], within 2·10⁻⁷).
pub fn sinusoidal(x: &[f32], group: usize, div_term: &Tensor<1>) -> Result<Tensor<2>> {
    let device = div_term.device();
    let omegas = div_term
        .clone()
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .map_err(|e| ReferenceError::Input(format!("div_term: {e:?}")))?;
    let group = group.max(1);
    if !x.len().is_multiple_of(group) {
        return Err(ReferenceError::Input(format!(
            "sinusoidal: {} values in groups of {group}",
            x.len()
        )));
    }
    let (half, rows) = (omegas.len(), x.len() / group);
    let d = 2 * half;
    let mut out = vec![0f32; rows * d];
    let inv = 1.0 / group as f32;
    let (mut acc_s, mut acc_c) = (vec![0f32; half], vec![0f32; half]);
    for (values, row) in x.chunks_exact(group).zip(out.chunks_exact_mut(d)) {
        acc_s.fill(0.0);
        acc_c.fill(0.0);
        for &v in values {
            // Over the frequencies: contiguous, so the loop vectorises.
            for ((s, c), &w) in acc_s.iter_mut().zip(acc_c.iter_mut()).zip(&omegas) {
                let (vs, vc) = sin_cos(v * w);
                *s += vs;
                *c += vc;
            }
        }
        for ((pair, &s), &c) in row.chunks_exact_mut(2).zip(&acc_s).zip(&acc_c) {
            if group == 1 {
                (pair[0], pair[1]) = (s, c);
            } else {
                (pair[0], pair[1]) = (s * inv, c * inv);
            }
        }
    }
    Ok(Tensor::from_data(TensorData::new(out, [rows, d]), &device))
}

/// `(sin x, cos x)` in f32 without a library call, so that loops over it vectorise: `x = k·π/2 +
/// r` (Cody–Waite reduction in three parts, |r| ≤ π/4), Taylor polynomials of degree 9 and 8 on
/// `r` (truncation below 3·10⁻⁸), and the quadrant `k mod 4` read from the rounding's low bits.
/// Within 2·10⁻⁷ of the correctly rounded values for |x| ≤ 10⁴ (the encodings' arguments are
/// below 100).
#[inline(always)]
fn sin_cos(x: f32) -> (f32, f32) {
    const FRAC_2_PI: f32 = core::f32::consts::FRAC_2_PI;
    // π/2 = P1 + P2 + P3, P1 and P2 with few significant bits so that k·P1, k·P2 are exact.
    const P1: f32 = 1.570_312_5;
    const P2: f32 = 4.837_513e-4;
    const P3: f32 = 7.549_79e-8;
    // 1.5 · 2²³: adding it rounds to the nearest integer k, held in the low mantissa bits.
    const ROUND: f32 = 12_582_912.0;
    let shifted = x * FRAC_2_PI + ROUND;
    let k = shifted - ROUND;
    let q = shifted.to_bits() & 3;
    let r = ((x - k * P1) - k * P2) - k * P3;
    let r2 = r * r;
    let sin_r = r + r
        * r2
        * (-1.0 / 6.0 + r2 * (1.0 / 120.0 + r2 * (-1.0 / 5040.0 + r2 * (1.0 / 362_880.0))));
    let cos_r = 1.0 + r2 * (-0.5 + r2 * (1.0 / 24.0 + r2 * (-1.0 / 720.0 + r2 * (1.0 / 40_320.0))));
    let (s, c) = if q & 1 == 0 {
        (sin_r, cos_r)
    } else {
        (cos_r, sin_r)
    };
    let s = if q & 2 == 0 { s } else { -s };
    let c = if (q + 1) & 2 == 0 { c } else { -c };
    (s, c)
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
    ) -> Result<Tensor<3>> {
        let pairs = l * l;
        let d_part = self.proj_d.forward(sinusoidal(&dist, 1, div_term)?);
        let [_, d] = d_part.dims();
        let a_part = match reduce {
            Reduce::Max => self
                .proj_a
                .forward(sinusoidal(&angles, 1, div_term)?)
                .reshape([pairs, k, d])
                .max_dim(1)
                .reshape([pairs, d]),
            // The mean commutes with the affine map: one projection per pair, not k.
            Reduce::Mean => self.proj_a.forward(sinusoidal(&angles, k, div_term)?),
        };
        Ok((d_part + a_part).reshape([l, l, d]))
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
    ) -> Result<Self> {
        let pe_d = sinusoidal(&dist, 1, div_term)?;
        let [_, d] = pe_d.dims();
        let pe_a = sinusoidal(&angles, k, div_term)?;
        Ok(FactoredEmbedding {
            pe_d: pe_d.reshape([l, l, d]),
            pe_a: pe_a.reshape([l, l, d]),
            proj: proj.clone(),
        })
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

#[cfg(test)]
mod tests {
    use super::sin_cos;

    /// Within 2·10⁻⁷ of f64's sine and cosine over the encodings' range and beyond.
    #[test]
    fn sin_cos_is_accurate() {
        let mut worst = 0f64;
        for i in -200_000..=200_000 {
            for x in [i as f32 * 5e-4, i as f32 * 0.05] {
                let (s, c) = sin_cos(x);
                let t = f64::from(x);
                worst = worst
                    .max((f64::from(s) - t.sin()).abs())
                    .max((f64::from(c) - t.cos()).abs());
            }
        }
        assert!(worst <= 2e-7, "max |Δ| = {worst:e}");
    }
}
