//! Training losses on burn tensors (facts §6.3, spec §5), each a scalar `[1]` tensor carrying
//! gradients: the overlap-aware circle loss, the point matching loss, Point2Skeleton's skeleton
//! loss, and the total `L_coarse + L_fine + w_skel · L_skel`.
//!
//! Reading of spec §5 for the total: `L_coarse` is the circle loss on the superpoint block plus
//! the circle loss on the skeleton block ("plus the same loss"); `L_fine` is one point matching
//! loss over the whole batch of GT-sampled patch pairs (superpoint and skeleton pairs together,
//! one mean over all their labelled cells); `L_skel` is the sum of the per-cloud skeleton losses
//! of ref and src ("per cloud").

use burn::tensor::{Bool, DType, Device, Int, Tensor, TensorData, activation};
use speal_core::config::TrainingConfig;
use speal_core::input::Point;
use speal_core::transformer::geometry::{expanded_sq_distance, sq_norms};
use speal_exporter::geometry::{Matrix4, apply_f32};

use super::ground_truth::Correspondences;

/// Errors of the losses.
#[derive(Debug, thiserror::Error)]
pub enum LossError {
    /// The inputs are inconsistent or degenerate.
    #[error("loss input: {0}")]
    Input(String),
}

/// Result of this module.
pub type Result<T> = std::result::Result<T, LossError>;

fn input(msg: String) -> LossError {
    LossError::Input(msg)
}

/// A float tensor of `shape` from host values, in `dtype`.
fn host<const D: usize>(
    values: Vec<f32>,
    shape: [usize; D],
    dtype: DType,
    device: &Device,
) -> Tensor<D> {
    Tensor::<D>::from_data(TensorData::new(values, shape), device).cast(dtype)
}

fn host_bool<const D: usize>(
    values: Vec<bool>,
    shape: [usize; D],
    device: &Device,
) -> Tensor<D, Bool> {
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// Max-shifted log-sum-exp of `x` `[n, m]` along `dim`, kept (the shift is a constant: its
/// gradient cancels).
fn log_sum_exp(x: Tensor<2>, dim: usize) -> Tensor<2> {
    let top = x.clone().max_dim(dim).detach();
    top.clone() + (x - top).exp().sum_dim(dim).log()
}

/// Mean of `values` `[n, 1]` or `[1, n]` over the entries flagged in `keep`, or a constant 0
/// when none is (the official mean of an empty set is NaN).
fn masked_mean<const D: usize>(values: Tensor<D>, keep: &[bool]) -> Tensor<1> {
    let count = keep.iter().filter(|&&k| k).count();
    let shape = values.dims();
    let device = values.device();
    let dtype = values.dtype();
    let mask = host(
        keep.iter().map(|&k| f32::from(u8::from(k))).collect(),
        shape,
        dtype,
        &device,
    );
    let total = (values * mask).sum();
    total.div_scalar(count.max(1) as f64)
}

/// Parameters of the overlap-aware circle loss (facts §6.3).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CircleParams {
    /// Δp.
    pub positive_margin: f32,
    /// Δn.
    pub negative_margin: f32,
    /// O_p.
    pub positive_optimal: f32,
    /// O_n.
    pub negative_optimal: f32,
    /// γ.
    pub log_scale: f32,
    /// Overlap above which a pair is positive.
    pub positive_overlap: f32,
}

impl CircleParams {
    /// The parameters of `config.training` (`circle_margins` = Δp, Δn, O_p, O_n;
    /// `circle_log_scale`; `overlap_threshold`).
    pub fn from_config(training: &TrainingConfig) -> Self {
        let [
            positive_margin,
            negative_margin,
            positive_optimal,
            negative_optimal,
        ] = training.circle_margins;
        Self {
            positive_margin,
            negative_margin,
            positive_optimal,
            negative_optimal,
            log_scale: training.circle_log_scale,
            positive_overlap: training.overlap_threshold,
        }
    }
}

/// The cells and lines of a circle loss: overlaps `[n × m]`, positive and negative cells, and
/// the rows and columns with at least one of each (the lines the loss averages over).
struct CircleLines {
    overlap: Vec<f32>,
    pos: Vec<bool>,
    neg: Vec<bool>,
    rows: Vec<bool>,
    cols: Vec<bool>,
}

fn circle_lines(
    n: usize,
    m: usize,
    gt: &Correspondences,
    params: &CircleParams,
) -> Result<CircleLines> {
    let mut overlap = vec![0f32; n * m];
    for ((&i, &j), &o) in gt.ref_index.iter().zip(&gt.src_index).zip(&gt.overlap) {
        let (i, j) = (i as usize, j as usize);
        if i >= n || j >= m || !o.is_finite() {
            return Err(input(format!(
                "circle loss: GT pair ({i}, {j}) with overlap {o} outside {n} × {m}"
            )));
        }
        overlap[i * m + j] = o;
    }
    let pos: Vec<bool> = overlap
        .iter()
        .map(|&o| o > params.positive_overlap)
        .collect();
    let neg: Vec<bool> = overlap.iter().map(|&o| o == 0.0).collect();
    let line_ok = |cells: &mut dyn Iterator<Item = usize>| {
        let (mut p, mut q) = (false, false);
        for c in cells {
            p |= pos[c];
            q |= neg[c];
        }
        p && q
    };
    let rows: Vec<bool> = (0..n)
        .map(|i| line_ok(&mut (0..m).map(|j| i * m + j)))
        .collect();
    let cols: Vec<bool> = (0..m)
        .map(|j| line_ok(&mut (0..n).map(|i| i * m + j)))
        .collect();
    Ok(CircleLines {
        overlap,
        pos,
        neg,
        rows,
        cols,
    })
}

/// The smallest value [`circle_loss`] can take for `n × m` features with the GT `gt`: every
/// weight zero (positives within `O_p`, negatives beyond `O_n`) leaves `exp(0) = 1` per entry
/// in each log-sum-exp, so a row costs `softplus(2 ln m) / γ` and a column
/// `softplus(2 ln n) / γ`; ½ (the row term if some row counts + the column term if some
/// column counts). The loss above this floor is what training can still remove.
pub fn circle_floor(
    n: usize,
    m: usize,
    gt: &Correspondences,
    params: &CircleParams,
) -> Result<f64> {
    let lines = circle_lines(n, m, gt, params)?;
    let gamma = f64::from(params.log_scale);
    let side = |count: usize, any: bool| {
        let x = 2.0 * (count as f64).ln();
        if any {
            // softplus(x) = ln(1 + eˣ), written to stay finite for large x.
            (x.max(0.0) + (-x.abs()).exp().ln_1p()) / gamma
        } else {
            0.0
        }
    };
    let rows = side(m, lines.rows.iter().any(|&r| r));
    let cols = side(n, lines.cols.iter().any(|&c| c));
    Ok(0.5 * (rows + cols))
}

/// The overlap-aware circle loss (facts §6.3) of L2-normalised `reference` `[N, C]` against
/// `source` `[M, C]` features with the GT overlaps `gt` (indices into those rows; every other
/// pair has overlap 0): `d = sqrt(max(2 − 2 a·b, 0))`; pos = `O > positive_overlap`, neg =
/// `O = 0`; detached weights `β⁺ = max(0, d − 1e5[¬pos] − O_p)·sqrt(O[pos])`,
/// `β⁻ = max(0, O_n − d − 1e5[¬neg])`; per row and per column
/// `softplus(LSE(γ(d − Δp)β⁺) + LSE(γ(Δn − d)β⁻)) / γ` (zero-weight entries included in the
/// LSEs); ½ (mean over rows with ≥ 1 positive and ≥ 1 negative + the same over columns). A side
/// without such a line contributes 0.
pub fn circle_loss(
    reference: Tensor<2>,
    source: Tensor<2>,
    gt: &Correspondences,
    params: &CircleParams,
) -> Result<Tensor<1>> {
    let ([n, c], [m, c2]) = (reference.dims(), source.dims());
    if c != c2 {
        return Err(input(format!(
            "circle loss: feature widths {c} (ref) and {c2} (src) differ"
        )));
    }
    if !(params.log_scale.is_finite() && params.log_scale > 0.0) {
        return Err(input(format!(
            "circle loss: log scale {} is not positive",
            params.log_scale
        )));
    }
    let CircleLines {
        overlap,
        pos,
        neg,
        rows,
        cols,
    } = circle_lines(n, m, gt, params)?;

    let device = reference.device();
    let dtype = reference.dtype();
    let dist = (reference.matmul(source.transpose()).mul_scalar(-2.0))
        .add_scalar(2.0)
        .clamp_min(0.0)
        .sqrt();
    let flag = |f: &[bool], on: f32, off: f32| {
        host(
            f.iter().map(|&b| if b { on } else { off }).collect(),
            [n, m],
            dtype,
            &device,
        )
    };
    let sqrt_overlap = host(
        overlap
            .iter()
            .zip(&pos)
            .map(|(&o, &p)| if p { o.sqrt() } else { 0.0 })
            .collect(),
        [n, m],
        dtype,
        &device,
    );
    let fixed = dist.clone().detach();
    let beta_pos = (fixed.clone() - flag(&pos, 0.0, 1e5))
        .sub_scalar(params.positive_optimal as f64)
        .clamp_min(0.0)
        * sqrt_overlap;
    let beta_neg = (fixed.neg() - flag(&neg, 0.0, 1e5))
        .add_scalar(params.negative_optimal as f64)
        .clamp_min(0.0);
    let gamma = params.log_scale as f64;
    let pos_logits = dist
        .clone()
        .sub_scalar(params.positive_margin as f64)
        .mul_scalar(gamma)
        * beta_pos;
    let neg_logits = dist
        .neg()
        .add_scalar(params.negative_margin as f64)
        .mul_scalar(gamma)
        * beta_neg;
    let side = |dim: usize| {
        let sum = log_sum_exp(pos_logits.clone(), dim) + log_sum_exp(neg_logits.clone(), dim);
        activation::softplus(sum, 1.0).div_scalar(gamma)
    };
    let row_loss = masked_mean(side(1), &rows);
    let col_loss = masked_mean(side(0), &cols);
    Ok((row_loss + col_loss).mul_scalar(0.5))
}

/// The patch pairs of a point-matching batch: `P × K` slots per side into that side's fine
/// points, an index `≥ fine.len()` marking an invalid slot.
#[derive(Debug, Clone, Copy)]
pub struct PatchBatch<'a> {
    /// Ref fine points.
    pub ref_fine: &'a [Point],
    /// Src fine points.
    pub src_fine: &'a [Point],
    /// Ref patch slots, `P × K`.
    pub ref_knn: &'a [u32],
    /// Src patch slots, `P × K`.
    pub src_knn: &'a [u32],
    /// Patch size `K`.
    pub k: usize,
}

impl PatchBatch<'_> {
    /// Number of pairs `P`.
    pub fn len(&self) -> usize {
        self.ref_knn.len().checked_div(self.k).unwrap_or(0)
    }

    /// Whether the batch has no pair.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Labels of the point matching loss (facts §6.3), `P × (K+1) × (K+1)` row-major: with the src
/// patch points moved by `transform`, `gt_ij = valid_i ∧ valid_j ∧ ‖x_i − T y_j‖² < r²`
/// (expanded formula) in the `K × K` block; a valid row without a gt labels its dustbin column
/// cell, a valid column without a gt its dustbin row cell; the corner is never labelled.
pub fn point_matching_labels(
    batch: &PatchBatch<'_>,
    transform: &Matrix4,
    radius: f32,
) -> Result<Vec<bool>> {
    let k = batch.k;
    if k == 0
        || batch.ref_knn.len() != batch.src_knn.len()
        || !batch.ref_knn.len().is_multiple_of(k)
    {
        return Err(input(format!(
            "point matching: {} ref and {} src slots for patches of {k}",
            batch.ref_knn.len(),
            batch.src_knn.len()
        )));
    }
    if !transform.iter().flatten().all(|v| v.is_finite()) {
        return Err(input("point matching: the transform is not finite".into()));
    }
    let n = k + 1;
    let p = batch.len();
    let r2 = radius * radius;
    let gather = |fine: &[Point], slots: &[u32], moved: bool| -> Vec<Option<(Point, f32)>> {
        slots
            .iter()
            .map(|&j| {
                fine.get(j as usize).map(|&q| {
                    let q = if moved { apply_f32(transform, q) } else { q };
                    let mut nn = [0f32];
                    sq_norms(&[q], &mut nn);
                    (q, nn[0])
                })
            })
            .collect()
    };
    let refs = gather(batch.ref_fine, batch.ref_knn, false);
    let srcs = gather(batch.src_fine, batch.src_knn, true);
    let mut labels = vec![false; p * n * n];
    for b in 0..p {
        let cells = &mut labels[b * n * n..(b + 1) * n * n];
        let (rs, ss) = (&refs[b * k..(b + 1) * k], &srcs[b * k..(b + 1) * k]);
        for (i, x) in rs.iter().enumerate() {
            for (j, y) in ss.iter().enumerate() {
                if let (Some((x, xx)), Some((y, yy))) = (x, y) {
                    cells[i * n + j] = expanded_sq_distance(x, y, *xx, *yy) < r2;
                }
            }
        }
        for (i, x) in rs.iter().enumerate() {
            cells[i * n + k] = x.is_some() && !(0..k).any(|j| cells[i * n + j]);
        }
        for (j, y) in ss.iter().enumerate() {
            cells[k * n + j] = y.is_some() && !(0..k).any(|i| cells[i * n + j]);
        }
    }
    Ok(labels)
}

/// The point matching loss (facts §6.3): `−mean` of the log assignment `log_q`
/// `[P, K+1, K+1]` (the output of the optimal transport, any float dtype) over the cells
/// flagged in `labels` (from [`point_matching_labels`]), returned as an f32 `[1]` tensor.
/// Errors when no cell is labelled.
pub fn point_matching_loss(log_q: Tensor<3>, labels: &[bool]) -> Result<Tensor<1>> {
    let shape = log_q.dims();
    if labels.len() != shape.iter().product::<usize>() {
        return Err(input(format!(
            "point matching: {} labels for a {shape:?} assignment",
            labels.len()
        )));
    }
    let count = labels.iter().filter(|&&l| l).count();
    if count == 0 {
        return Err(input("point matching: no labelled cell".into()));
    }
    let device = log_q.device();
    let unlabelled = host_bool(labels.to_vec(), shape, &device).bool_not();
    let sum = log_q.mask_fill(unlabelled, 0.0).sum();
    Ok(sum.div_scalar(count as f64).neg().cast(DType::F32))
}

/// A lower bound of [`point_matching_loss`] for `labels` `[P, K+1, K+1]`, whatever the scores:
/// the optimal transport gives every real row and every real column a marginal of 1, so a
/// line with `k` labelled cells costs at least `k ln k` (Jensen: `−Σ log p ≥ k ln k` when
/// `Σ p ≤ 1`), and the loss is at least `max(Σ_rows k ln k, Σ_cols k ln k) / labels`. It is not
/// zero where the positive radius lets a point match two: what training cannot remove.
pub fn point_matching_floor(labels: &[bool], k: usize) -> f64 {
    let n = k + 1;
    let count = labels.iter().filter(|&&l| l).count();
    if count == 0 || !labels.len().is_multiple_of(n * n) {
        return 0.0;
    }
    let xlogx = |c: usize| {
        if c > 1 {
            c as f64 * (c as f64).ln()
        } else {
            0.0
        }
    };
    let (mut rows, mut cols) = (0.0, 0.0);
    for cells in labels.chunks_exact(n * n) {
        for i in 0..k {
            rows += xlogx((0..n).filter(|&j| cells[i * n + j]).count());
            cols += xlogx((0..n).filter(|&j| cells[j * n + i]).count());
        }
    }
    rows.max(cols) / count as f64
}

/// Squared distances under which a point-to-point distance counts as 0 in the skeleton loss:
/// `sqrt(max(d², ε))`, so that coincident points (a skeleton point on a superpoint) get the
/// norm's zero subgradient instead of an infinite one.
const SKELETON_DIST_EPS: f64 = 1e-24;

/// Euclidean distances `[A, B]` between the rows of `a` `[A, 3]` and `b` `[B, 3]` (direct
/// differences).
fn distances(a: Tensor<2>, b: Tensor<2>) -> Tensor<2> {
    let ([na, _], [nb, _]) = (a.dims(), b.dims());
    let diff = a.reshape([na, 1, 3]) - b.reshape([1, nb, 3]);
    diff.powi_scalar(2)
        .sum_dim(2)
        .reshape([na, nb])
        .clamp_min(SKELETON_DIST_EPS)
        .sqrt()
}

/// Point2Skeleton's skeleton loss of one cloud (spec §5) on the superpoints `superpoints` (n,
/// constants) with skeleton points `points` `[N_s, 3]` and radii `radii` `[N_s]`:
/// `L_s + 0.3 L_p2s + 0.4 L_r`, with the sampling loss over the 8 samples `s + r·u`,
/// `u ∈ {(±1, ±1, ±1)/√3}` (each sample's distance to the nearest superpoint / 8N_s + each
/// superpoint's distance to the nearest sample / n), the point-to-sphere loss
/// (`Σ_i |‖p̂_i − s_j*‖ − r_j*| / n + Σ_j |‖s_j − p̂_i*‖ − r_j| / N_s`, nearest partners) and the
/// radius loss `−Σ_j r_j / N_s`.
pub fn skeleton_loss(
    superpoints: &[Point],
    points: Tensor<2>,
    radii: Tensor<1>,
) -> Result<Tensor<1>> {
    let [ns, w] = points.dims();
    let n = superpoints.len();
    if w != 3 || radii.dims() != [ns] || ns == 0 || n == 0 {
        return Err(input(format!(
            "skeleton loss: {n} superpoints, skeleton {:?}, radii {:?}",
            [ns, w],
            radii.dims()
        )));
    }
    if let Some(i) = superpoints
        .iter()
        .position(|p| !p.iter().all(|v| v.is_finite()))
    {
        return Err(input(format!(
            "skeleton loss: superpoint {i} is not finite"
        )));
    }
    let device = points.device();
    let dtype = points.dtype();
    let cloud = host(
        superpoints.iter().flatten().copied().collect(),
        [n, 3],
        dtype,
        &device,
    );
    let e = 1.0 / 3f32.sqrt();
    let mut dirs = Vec::with_capacity(24);
    for sx in [e, -e] {
        for sy in [e, -e] {
            for sz in [e, -e] {
                dirs.extend([sx, sy, sz]);
            }
        }
    }
    let dirs = host(dirs, [1, 8, 3], dtype, &device);
    let samples = (points.clone().reshape([ns, 1, 3]) + radii.clone().reshape([ns, 1, 1]) * dirs)
        .reshape([ns * 8, 3]);
    let to_samples = distances(samples, cloud.clone());
    let sampling = to_samples
        .clone()
        .min_dim(1)
        .sum()
        .div_scalar((8 * ns) as f64)
        + to_samples.min_dim(0).sum().div_scalar(n as f64);

    let to_centres = distances(cloud, points);
    let nearest: Tensor<1, Int> = to_centres.clone().argmin(1).reshape([n]);
    let first = (to_centres.clone().min_dim(1).reshape([n]) - radii.clone().select(0, nearest))
        .abs()
        .sum()
        .div_scalar(n as f64);
    let second = (to_centres.min_dim(0).reshape([ns]) - radii.clone())
        .abs()
        .sum()
        .div_scalar(ns as f64);
    let point_to_sphere = first + second;
    let radius = radii.sum().div_scalar(ns as f64).neg();
    Ok(sampling + point_to_sphere.mul_scalar(0.3) + radius.mul_scalar(0.4))
}

/// The loss terms of a training step (spec §5).
#[derive(Debug, Clone)]
pub struct LossTerms {
    /// Circle loss on the superpoint block.
    pub coarse_nodes: Tensor<1>,
    /// Circle loss on the skeleton block (SPEAL only).
    pub coarse_skeleton: Option<Tensor<1>>,
    /// Point matching loss over the GT-sampled patch pairs.
    pub fine: Tensor<1>,
    /// Skeleton losses of the clouds (SPEAL only; ref and src).
    pub skeleton: Vec<Tensor<1>>,
    /// The sum of both circle losses' floors ([`circle_floor`]): the least `coarse_nodes` +
    /// `coarse_skeleton` can reach on this pair.
    pub coarse_floor: f64,
    /// A lower bound of `fine` on this pair's labels ([`point_matching_floor`]).
    pub fine_floor: f64,
}

impl LossTerms {
    /// `L_coarse + L_fine + w_skel · L_skel` (spec §5): `L_coarse` the sum of both circle
    /// losses, `L_skel` the sum of the per-cloud skeleton losses, `w_skel` =
    /// `skeleton_loss_weight`.
    pub fn total(&self, training: &TrainingConfig) -> Tensor<1> {
        let mut total = self.coarse_nodes.clone() + self.fine.clone();
        if let Some(c) = &self.coarse_skeleton {
            total = total + c.clone();
        }
        let w = f64::from(training.skeleton_loss_weight);
        for s in &self.skeleton {
            total = total + s.clone().mul_scalar(w);
        }
        total
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::autodiff_device;
    use speal_exporter::geometry::IDENTITY;

    fn tensor<const D: usize>(values: &[f64], shape: [usize; D]) -> Tensor<D> {
        let v: Vec<f32> = values.iter().map(|&x| x as f32).collect();
        Tensor::from_data(TensorData::new(v, shape), &autodiff_device()).require_grad()
    }

    fn read<const D: usize>(t: Tensor<D>) -> Vec<f64> {
        t.try_into_vec_as::<f64>().unwrap()
    }

    fn unit2(deg: f64) -> [f64; 2] {
        let a = deg.to_radians();
        [a.cos(), a.sin()]
    }

    /// The circle loss straight from facts §6.3, in f64.
    fn circle_expected(a: &[[f64; 2]], b: &[[f64; 2]], o: &[Vec<f64>], p: &CircleParams) -> f64 {
        let (n, m) = (a.len(), b.len());
        let (dp, dn, op, on, g, t) = (
            f64::from(p.positive_margin),
            f64::from(p.negative_margin),
            f64::from(p.positive_optimal),
            f64::from(p.negative_optimal),
            f64::from(p.log_scale),
            f64::from(p.positive_overlap),
        );
        let d = |i: usize, j: usize| {
            (2.0 - 2.0 * (a[i][0] * b[j][0] + a[i][1] * b[j][1]))
                .max(0.0)
                .sqrt()
        };
        let pos = |i: usize, j: usize| o[i][j] > t;
        let neg = |i: usize, j: usize| o[i][j] == 0.0;
        let lp = |i: usize, j: usize| {
            let beta = if pos(i, j) {
                (d(i, j) - op).max(0.0) * o[i][j].sqrt()
            } else {
                0.0
            };
            g * (d(i, j) - dp) * beta
        };
        let ln = |i: usize, j: usize| {
            let beta = if neg(i, j) {
                (on - d(i, j)).max(0.0)
            } else {
                0.0
            };
            g * (dn - d(i, j)) * beta
        };
        let lse = |v: Vec<f64>| v.iter().map(|x| x.exp()).sum::<f64>().ln();
        let softplus = |x: f64| (1.0 + x.exp()).ln();
        let (mut rs, mut rc) = (0.0, 0);
        for i in 0..n {
            if (0..m).any(|j| pos(i, j)) && (0..m).any(|j| neg(i, j)) {
                let l = lse((0..m).map(|j| lp(i, j)).collect())
                    + lse((0..m).map(|j| ln(i, j)).collect());
                rs += softplus(l) / g;
                rc += 1;
            }
        }
        let (mut cs, mut cc) = (0.0, 0);
        for j in 0..m {
            if (0..n).any(|i| pos(i, j)) && (0..n).any(|i| neg(i, j)) {
                let l = lse((0..n).map(|i| lp(i, j)).collect())
                    + lse((0..n).map(|i| ln(i, j)).collect());
                cs += softplus(l) / g;
                cc += 1;
            }
        }
        let mean = |s: f64, c: usize| if c == 0 { 0.0 } else { s / c as f64 };
        0.5 * (mean(rs, rc) + mean(cs, cc))
    }

    fn gt_of(o: &[Vec<f64>]) -> Correspondences {
        let mut gt = Correspondences::default();
        for (i, row) in o.iter().enumerate() {
            for (j, &v) in row.iter().enumerate() {
                if v > 0.0 {
                    gt.ref_index.push(i as u32);
                    gt.src_index.push(j as u32);
                    gt.overlap.push(v as f32);
                }
            }
        }
        gt
    }

    #[test]
    fn circle_loss_matches_the_formula() {
        // Ref 0 ≈ src 0 (d < O_p: a positive of zero weight); ref 2 / src 2 a weighted
        // positive; src 3 at ~120° from ref 0 (d > O_n: a negative of zero weight); row 1 and
        // column 1 have no positive (overlap 0.05 is neither), so they are left out.
        let a = [unit2(0.0), unit2(60.0), unit2(200.0)];
        let b = [unit2(3.0), unit2(70.0), unit2(230.0), unit2(120.0)];
        let o = vec![
            vec![0.8, 0.0, 0.0, 0.0],
            vec![0.0, 0.05, 0.0, 0.0],
            vec![0.0, 0.0, 0.3, 0.0],
        ];
        for base in [
            speal_core::Preset::SpealKitti.config().training,
            speal_core::Preset::GeoTransformer3DMatch.config().training,
        ] {
            let mut params = CircleParams::from_config(&base);
            for gamma in [params.log_scale, 4.0] {
                params.log_scale = gamma;
                let ra = tensor(&a.concat(), [3, 2]);
                let rb = tensor(&b.concat(), [4, 2]);
                let loss = circle_loss(ra.clone(), rb.clone(), &gt_of(&o), &params).unwrap();
                let want = circle_expected(&a, &b, &o, &params);
                let got = read(loss.clone())[0];
                assert!(
                    (got - want).abs() <= 1e-5 * want.abs().max(1.0),
                    "{got} vs {want}"
                );
                let grads = loss.backward();
                let ga = read(ra.grad(&grads).unwrap());
                let gb = read(rb.grad(&grads).unwrap());
                assert!(ga.iter().chain(&gb).all(|g| g.is_finite()));
                // Row 2 and column 2 carry a weighted positive: their features move.
                assert!(ga[4].abs() + ga[5].abs() > 1e-6, "{ga:?}");
                assert!(gb[4].abs() + gb[5].abs() > 1e-6, "{gb:?}");
            }
        }
    }

    #[test]
    fn circle_loss_reaches_its_floor_when_every_weight_is_zero() {
        // One-hot features: matched rows at d = 0 ≤ O_p, all others at d = √2 ≥ O_n (1.4).
        let params = CircleParams::from_config(&speal_core::Preset::SpealKitti.config().training);
        let (n, m) = (3usize, 4usize);
        let onehot = |rows: usize| {
            let mut v = vec![0f64; rows * 4];
            for r in 0..rows {
                v[r * 4 + r] = 1.0;
            }
            tensor(&v, [rows, 4])
        };
        let o = vec![
            vec![0.9, 0.0, 0.0, 0.0],
            vec![0.0, 0.5, 0.0, 0.0],
            vec![0.0, 0.0, 0.3, 0.0],
        ];
        let gt = gt_of(&o);
        let loss = read(circle_loss(onehot(n), onehot(m), &gt, &params).unwrap())[0];
        let floor = circle_floor(n, m, &gt, &params).unwrap();
        let softplus = |x: f64| (1.0 + x.exp()).ln();
        let gamma = f64::from(params.log_scale);
        let want =
            0.5 * (softplus(2.0 * (m as f64).ln()) + softplus(2.0 * (n as f64).ln())) / gamma;
        assert!((floor - want).abs() < 1e-12, "{floor} vs {want}");
        assert!((loss - floor).abs() < 1e-6, "loss {loss}, floor {floor}");
        // Any other arrangement costs more.
        let a = [unit2(0.0), unit2(60.0), unit2(200.0)];
        let b = [unit2(3.0), unit2(70.0), unit2(230.0), unit2(120.0)];
        let other = circle_loss(
            tensor(&a.concat(), [3, 2]),
            tensor(&b.concat(), [4, 2]),
            &gt,
            &params,
        );
        let other = read(other.unwrap())[0];
        assert!(other > floor + 0.01, "{other} vs floor {floor}");
        // No line with a positive: floor 0, as the loss.
        let none = gt_of(&[vec![0.05, 0.0, 0.0, 0.0]]);
        assert_eq!(circle_floor(1, 4, &none, &params).unwrap(), 0.0);
    }

    #[test]
    fn circle_loss_without_positives_is_zero() {
        let params = CircleParams::from_config(&speal_core::Preset::SpealKitti.config().training);
        let a = tensor(&[1.0, 0.0, 0.0, 1.0], [2, 2]);
        let b = tensor(&[0.6, 0.8], [1, 2]);
        let gt = Correspondences {
            ref_index: vec![0],
            src_index: vec![0],
            overlap: vec![0.05],
        };
        assert_eq!(
            read(circle_loss(a.clone(), b.clone(), &gt, &params).unwrap()),
            [0.0]
        );
        let bad = Correspondences {
            ref_index: vec![2],
            src_index: vec![0],
            overlap: vec![0.5],
        };
        assert!(circle_loss(a.clone(), b.clone(), &bad, &params).is_err());
        assert!(circle_loss(a, tensor(&[1.0, 0.0, 0.0], [1, 3]), &gt, &params).is_err());
    }

    #[test]
    fn point_matching_labels_and_loss_by_hand() {
        // T moves src by +x; r = 0.5.
        let mut t = IDENTITY;
        t[0][3] = 1.0;
        let ref_fine = [[1.0, 0.0, 0.0], [5.0, 0.0, 0.0], [9.0, 9.0, 9.0]];
        let src_fine = [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [8.0, 0.0, 0.0]];
        // Pair 0: ref {0, 1}, src {0, invalid}: one gt, ref 1 to the dustbin.
        // Pair 1: ref {1, 2}, src {1, 2}: nothing matches, all four to the dustbins.
        let batch = PatchBatch {
            ref_fine: &ref_fine,
            src_fine: &src_fine,
            ref_knn: &[0, 1, 1, 2],
            src_knn: &[0, 3, 1, 2],
            k: 2,
        };
        let labels = point_matching_labels(&batch, &t, 0.5).unwrap();
        let cells = |list: &[(usize, usize, usize)]| {
            let mut v = vec![false; 18];
            for &(p, i, j) in list {
                v[p * 9 + i * 3 + j] = true;
            }
            v
        };
        let expected = cells(&[
            (0, 0, 0),
            (0, 1, 2),
            (1, 0, 2),
            (1, 1, 2),
            (1, 2, 0),
            (1, 2, 1),
        ]);
        assert_eq!(labels, expected);

        let q: Vec<f64> = (0..18).map(|i| -0.1 * i as f64 - 0.05).collect();
        let want = -[0, 5, 11, 14, 15, 16].iter().map(|&c| q[c]).sum::<f64>() / 6.0;
        for dtype in [DType::F32, DType::F64] {
            let leaf = tensor(&q, [2, 3, 3]);
            let loss = point_matching_loss(leaf.clone().cast(dtype), &labels).unwrap();
            let got = read(loss.clone())[0];
            assert!((got - want).abs() < 1e-6, "{got} vs {want}");
            let grad = read(leaf.grad(&loss.backward()).unwrap());
            for (c, g) in grad.iter().enumerate() {
                let w = if expected[c] { -1.0 / 6.0 } else { 0.0 };
                assert!((g - w).abs() < 1e-6, "cell {c}: {g}");
            }
        }
        assert!(point_matching_loss(tensor(&q, [2, 3, 3]), &[false; 18]).is_err());
        assert!(point_matching_loss(tensor(&q, [2, 3, 3]), &labels[..9]).is_err());
    }

    #[test]
    fn point_matching_loss_trains_the_transport_scores() {
        use crate::reference::registration::optimal_transport;
        let (p, k) = (2, 3);
        let mut t = IDENTITY;
        t[1][3] = -0.5;
        let ref_fine = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 2.0, 0.0],
            [3.0, 3.0, 3.0],
        ];
        let src_fine = [[0.0, 0.5, 0.0], [1.0, 0.6, 0.0], [5.0, 5.0, 5.0]];
        let batch = PatchBatch {
            ref_fine: &ref_fine,
            src_fine: &src_fine,
            ref_knn: &[0, 1, 2, 1, 3, 4],
            src_knn: &[0, 1, 2, 2, 0, 3],
            k,
        };
        let labels = point_matching_labels(&batch, &t, 0.3).unwrap();
        let scores: Vec<f64> = (0..p * k * k)
            .map(|i| ((i * 7) % 5) as f64 * 0.3 - 0.6)
            .collect();
        let leaf = tensor(&scores, [p, k, k]);
        let valid = |knn: &[u32], n: usize| {
            host_bool(
                knn.iter().map(|&j| (j as usize) < n).collect(),
                [p, k],
                &autodiff_device(),
            )
        };
        let q = optimal_transport(
            leaf.clone(),
            valid(batch.ref_knn, 4),
            valid(batch.src_knn, 3),
            1.0,
            20,
        );
        let q_values = read(q.clone());
        let count = labels.iter().filter(|&&l| l).count() as f64;
        let want = -q_values
            .iter()
            .zip(&labels)
            .filter(|(_, l)| **l)
            .map(|(v, _)| v)
            .sum::<f64>()
            / count;
        let loss = point_matching_loss(q, &labels).unwrap();
        assert!((read(loss.clone())[0] - want).abs() < 1e-5 * want.abs().max(1.0));
        let g = read(leaf.grad(&loss.backward()).unwrap());
        assert!(g.iter().all(|v| v.is_finite()));
        // The gt cell (ref 0, src 0) of pair 0 is pulled up.
        assert!(g[0] < 0.0, "{g:?}");
    }

    /// Point2Skeleton's loss straight from spec §5, in f64.
    fn skeleton_expected(p: &[[f64; 3]], s: &[[f64; 3]], r: &[f64]) -> f64 {
        let d = |a: [f64; 3], b: [f64; 3]| {
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
        };
        let e = 1.0 / 3f64.sqrt();
        let mut samples = Vec::new();
        for (c, &rad) in s.iter().zip(r) {
            for sx in [e, -e] {
                for sy in [e, -e] {
                    for sz in [e, -e] {
                        samples.push([c[0] + rad * sx, c[1] + rad * sy, c[2] + rad * sz]);
                    }
                }
            }
        }
        let nearest = |x: [f64; 3], set: &[[f64; 3]]| {
            (0..set.len())
                .min_by(|&a, &b| d(x, set[a]).partial_cmp(&d(x, set[b])).unwrap())
                .unwrap()
        };
        let (n, ns) = (p.len() as f64, s.len() as f64);
        let ls = samples.iter().map(|&q| d(q, p[nearest(q, p)])).sum::<f64>() / (8.0 * ns)
            + p.iter()
                .map(|&x| d(x, samples[nearest(x, &samples)]))
                .sum::<f64>()
                / n;
        let lp2s = p
            .iter()
            .map(|&x| {
                let j = nearest(x, s);
                (d(x, s[j]) - r[j]).abs()
            })
            .sum::<f64>()
            / n
            + s.iter()
                .zip(r)
                .map(|(&c, &rad)| (d(c, p[nearest(c, p)]) - rad).abs())
                .sum::<f64>()
                / ns;
        let lr = -r.iter().sum::<f64>() / ns;
        ls + 0.3 * lp2s + 0.4 * lr
    }

    #[test]
    fn skeleton_loss_matches_the_formula_and_its_gradient() {
        let p = [
            [0.0, 0.0, 0.0],
            [1.0, 0.2, -0.3],
            [0.4, 1.1, 0.5],
            [-0.6, 0.3, 0.9],
        ];
        let s = [[0.3, 0.2, 0.1], [0.1, 0.7, 0.6]];
        let r = [0.25, 0.4];
        let sp: Vec<Point> = p.iter().map(|q| q.map(|v| v as f32)).collect();
        let st = tensor(&s.concat(), [2, 3]);
        let rt = tensor(&r, [2]);
        let loss = skeleton_loss(&sp, st.clone(), rt.clone()).unwrap();
        let want = skeleton_expected(&p, &s, &r);
        let got = read(loss.clone())[0];
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        let grads = loss.backward();
        let gs = read(st.grad(&grads).unwrap());
        let gr = read(rt.grad(&grads).unwrap());
        assert!(gs.iter().chain(&gr).all(|g| g.is_finite()));
        assert!(gs.iter().all(|g| g.abs() > 1e-4), "{gs:?}");
        assert!(gr.iter().all(|g| g.abs() > 1e-4), "{gr:?}");
        // Central differences of the f64 formula.
        let h = 1e-6;
        let fd = |f: &dyn Fn(f64) -> f64| (f(h) - f(-h)) / (2.0 * h);
        let ds = fd(&|e| {
            let mut s2 = s;
            s2[1][0] += e;
            skeleton_expected(&p, &s2, &r)
        });
        assert!(
            (gs[3] - ds).abs() < 1e-3 * ds.abs().max(1.0),
            "{} vs {ds}",
            gs[3]
        );
        let dr = fd(&|e| {
            let mut r2 = r;
            r2[0] += e;
            skeleton_expected(&p, &s, &r2)
        });
        assert!(
            (gr[0] - dr).abs() < 1e-3 * dr.abs().max(1.0),
            "{} vs {dr}",
            gr[0]
        );
    }

    #[test]
    fn skeleton_loss_on_a_superpoint_has_finite_gradients() {
        let sp: Vec<Point> = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let st = tensor(&[0.0, 0.0, 0.0], [1, 3]);
        let rt = tensor(&[0.5], [1]);
        let loss = skeleton_loss(&sp, st.clone(), rt).unwrap();
        let g = read(st.grad(&loss.backward()).unwrap());
        assert!(g.iter().all(|v| v.is_finite()), "{g:?}");
        assert!(skeleton_loss(&[], tensor(&[0.0; 3], [1, 3]), tensor(&[0.5], [1])).is_err());
        assert!(skeleton_loss(&sp, tensor(&[0.0; 3], [1, 3]), tensor(&[0.5, 0.1], [2])).is_err());
    }

    #[test]
    fn point_matching_floor_by_hand() {
        // K = 2, one patch pair: row 0 labels columns 0 and 1 (2 ln 2), row 1 its dustbin
        // cell, column 1 also labelled by row 0 only; columns: col 0 one label, col 1 one.
        let k = 2;
        let mut cells = vec![false; 9];
        cells[0] = true; // (0, 0)
        cells[1] = true; // (0, 1)
        cells[5] = true; // (1, dustbin)
        let want = 2.0 * 2f64.ln() / 3.0;
        assert!((point_matching_floor(&cells, k) - want).abs() < 1e-12);
        // The loss of the best assignment for these labels reaches the bound: p = ½, ½ in
        // row 0 and 1 in row 1's dustbin.
        let mut log_q = vec![-30.0f64; 9];
        log_q[0] = 0.5f64.ln();
        log_q[1] = 0.5f64.ln();
        log_q[5] = 0.0;
        let loss = read(point_matching_loss(tensor(&log_q, [1, 3, 3]), &cells).unwrap())[0];
        assert!((loss - want).abs() < 1e-6, "{loss} vs {want}");
        // One label per line: no floor.
        let mut single = vec![false; 9];
        single[0] = true;
        single[4] = true;
        assert_eq!(point_matching_floor(&single, k), 0.0);
        // Column bound larger: rows 0 and 1 both label column 0.
        let mut col = vec![false; 9];
        col[0] = true;
        col[3] = true;
        assert!((point_matching_floor(&col, k) - 2f64.ln()).abs() < 1e-12);
    }

    #[test]
    fn total_weights_the_skeleton_terms() {
        let mut training = speal_core::Preset::SpealKitti.config().training;
        training.skeleton_loss_weight = 2.0;
        let terms = LossTerms {
            coarse_nodes: tensor(&[1.5], [1]),
            coarse_skeleton: Some(tensor(&[0.25], [1])),
            fine: tensor(&[3.0], [1]),
            skeleton: vec![tensor(&[0.5], [1]), tensor(&[-0.125], [1])],
            coarse_floor: 0.0,
            fine_floor: 0.0,
        };
        let want = 1.5 + 0.25 + 3.0 + 2.0 * (0.5 - 0.125);
        assert!((read(terms.total(&training))[0] - want).abs() < 1e-6);
    }
}
