//! Patch scores, the learnable log-domain optimal transport (facts §5.4), local-to-global
//! registration (facts §5.5) and weighted Kabsch (facts §5.6), in burn.
//!
//! The P patch pairs are batched. The Sinkhorn iteration runs literally in the log domain
//! (max-shifted log-sum-exp, u then v, 100 iterations by default) in f64, so that it is the
//! converged value of the facts' iteration without f32 accumulation; everything else is f32
//! as in the original, except the Kabsch sums (f64) and the 3×3 rotation (core's pure-geometry
//! `kabsch::rotation`, an f64 SVD).
//!
//! Edge rules are the engine's (`speal_core::registration`): a pair without a valid slot on a
//! side gets `Q = −1e12` and no correspondences; row/column top-k ties go to the lower slot;
//! Kabsch counts negative and NaN weights as 0, normalises by `Σw + 1e-5`, takes
//! `d = −1` exactly when `det(V Uᵀ) < 0`, and gives the identity for `H = 0`, a non-finite `H`
//! or an SVD that does not converge.

use burn::tensor::{Bool, DType, Device, Int, Tensor, TensorData};
use speal_core::ModelConfig;
use speal_core::input::Point;
use speal_core::registration::kabsch;

use super::select::{
    read_bool, read_f32, read_f64, tensor_bool, tensor_f32, tensor_f64, tensor_int, top_k_mask,
};
use super::{ReferenceError, Result};

/// The score of masked cells (facts §5.4: `inf = 1e12`, negated).
pub const MASKED: f64 = -1e12;

/// Eps of the Kabsch weight normalisation `w / (Σw + eps)` (facts §5.6).
pub const WEIGHT_EPS: f64 = 1e-5;

/// The engine's transform type (`[R t; 0 1]`, row-major, mapping src into ref) and identity.
pub use speal_core::registration::kabsch::{IDENTITY, Transform};

/// The fine points of one cloud and their raw features `[N_f, c]`.
#[derive(Debug, Clone)]
pub struct FineCloud<'a> {
    /// Fine points (level 1).
    pub points: &'a [Point],
    /// Raw fine features.
    pub feats: Tensor<2>,
}

/// One local hypothesis (facts §5.5 step 6).
#[derive(Debug, Clone, PartialEq)]
pub struct Hypothesis {
    /// Its correspondences: `start..end` of the dense list.
    pub chunk: (usize, usize),
    /// The chunk's weighted Kabsch estimate.
    pub transform: Transform,
    /// Unweighted inliers over all correspondences.
    pub inliers: u32,
}

/// Everything the registration stage computes, per pair arrays row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Registration {
    /// Patch size K.
    pub k: usize,
    /// `C_p = F_ref F_srcᵀ / sqrt(c)`, `P × K × K`.
    pub scores: Vec<f32>,
    /// Log-assignment `Q`, `P × (K+1) × (K+1)`, dustbins last.
    pub log_assignment: Vec<f32>,
    /// `exp(Q′)` on valid cells (0 elsewhere), `P × K × K`.
    pub assignment: Vec<f32>,
    /// Mutual top-k above the confidence threshold on valid pairs, `P × K × K`.
    pub correspondences: Vec<bool>,
    /// Dense correspondences, row-major over `(p, i, j)`: ref points.
    pub ref_points: Vec<Point>,
    /// Src points.
    pub src_points: Vec<Point>,
    /// Scores `exp(Q′)`.
    pub corr_scores: Vec<f32>,
    /// Local hypotheses of the chunks with enough correspondences, in order.
    pub hypotheses: Vec<Hypothesis>,
    /// Refinement estimates in order (the last is the result).
    pub refinements: Vec<Transform>,
    /// The estimate.
    pub transform: Transform,
    /// Inliers of the winning hypothesis (or of the all-correspondence seed).
    pub inliers: u32,
}

fn input(msg: String) -> ReferenceError {
    ReferenceError::Input(msg)
}

/// Gathered patch features `[P, K, c]` (zero rows at padding slots) and slot validity
/// `[P, K]` of one cloud; a slot index above `N_f` is an error.
pub fn gather_patches(
    cloud: &FineCloud<'_>,
    patches: &[u32],
    k: usize,
) -> Result<(Tensor<3>, Vec<bool>)> {
    let device = cloud.feats.device();
    let n = cloud.points.len();
    let [rows, c] = cloud.feats.dims();
    if rows != n {
        return Err(input(format!("{rows} feature rows for {n} fine points")));
    }
    if let Some(&bad) = patches.iter().find(|&&j| j as usize > n) {
        return Err(input(format!("patch slot {bad} beyond {n} fine points")));
    }
    let p = patches.len() / k;
    let padded = Tensor::cat(vec![cloud.feats.clone(), Tensor::zeros([1, c], &device)], 0);
    let idx: Vec<i64> = patches.iter().map(|&j| i64::from(j)).collect();
    let feats = padded
        .select(0, tensor_int(idx, [patches.len()], &device))
        .reshape([p, k, c]);
    Ok((feats, patches.iter().map(|&j| (j as usize) < n).collect()))
}

/// `C = F_ref F_srcᵀ / sqrt(c)` for gathered patch features `[P, K, c]` (facts §5.4, §8
/// item 29).
pub fn patch_scores(ref_feats: Tensor<3>, src_feats: Tensor<3>) -> Tensor<3> {
    let [_, _, c] = ref_feats.dims();
    ref_feats
        .matmul(src_feats.swap_dims(1, 2))
        .div_scalar((c as f32).sqrt())
}

/// Max-shifted log-sum-exp along `dim`, keeping it. The shift is detached: neither the value
/// nor the gradient of a log-sum-exp depends on it, so its backward is only the softmax.
fn log_sum_exp(x: Tensor<3>, dim: usize) -> Tensor<3> {
    let top = x.clone().max_dim(dim).detach();
    let shifted = x - top.clone();
    top + shifted.exp().sum_dim(dim).log()
}

/// The learnable log-domain optimal transport (facts §5.4) of a batch: scores `[P, K, K]`,
/// slot validity `[P, K]` per side, dustbin score `alpha`. Returns `Q` `[P, K+1, K+1]` in f64.
/// A pair without a valid row or column gets `Q = −1e12` everywhere.
///
/// This is the inference and validation form (the converged value without f32
/// accumulation); a training step calls [`optimal_transport_f32`], the same iteration in f32.
pub fn optimal_transport(
    scores: Tensor<3>,
    ref_valid: Tensor<2, Bool>,
    src_valid: Tensor<2, Bool>,
    alpha: f32,
    iterations: usize,
) -> Tensor<3> {
    let alpha = constant_alpha(alpha, &scores.device());
    optimal_transport_with(scores, ref_valid, src_valid, alpha, iterations, DType::F64)
}

/// [`optimal_transport`] in f32: the same cells, marginals and iterations; `Q` `[P, K+1, K+1]`
/// in f32. Half the memory of the f64 form for the graph a backward pass keeps, at f32
/// rounding of the iterates.
pub fn optimal_transport_f32(
    scores: Tensor<3>,
    ref_valid: Tensor<2, Bool>,
    src_valid: Tensor<2, Bool>,
    alpha: f32,
    iterations: usize,
) -> Tensor<3> {
    let alpha = constant_alpha(alpha, &scores.device());
    optimal_transport_with(scores, ref_valid, src_valid, alpha, iterations, DType::F32)
}

fn constant_alpha(alpha: f32, device: &Device) -> Tensor<1> {
    Tensor::<1>::from_data(TensorData::new(vec![alpha], [1]), device)
}

/// The log-domain Sinkhorn iteration of facts §5.4 in `dtype` (F32 or F64), with the dustbin
/// score as a one-element tensor so that training learns it (`optimal_transport.alpha`); the
/// point matching loss of a training step uses the f32 form (facts §6).
pub fn optimal_transport_with(
    scores: Tensor<3>,
    ref_valid: Tensor<2, Bool>,
    src_valid: Tensor<2, Bool>,
    alpha: Tensor<1>,
    iterations: usize,
    dtype: DType,
) -> Tensor<3> {
    let device = scores.device();
    let [p, k, _] = scores.dims();
    let n = k + 1;
    let full = |shape: [usize; 3], v: f64| -> Tensor<3> {
        let len = shape.iter().product();
        if dtype == DType::F64 {
            tensor_f64(vec![v; len], shape, &device)
        } else {
            tensor_f32(vec![v as f32; len], shape, &device)
        }
    };
    if p == 0 {
        return full([0, n, n], 0.0);
    }
    let alpha = alpha.cast(dtype).reshape([1, 1, 1]);
    let top = Tensor::cat(vec![scores.cast(dtype), alpha.clone().expand([p, k, 1])], 2);
    let z = Tensor::cat(vec![top, alpha.expand([p, 1, n])], 1);
    let with_dustbin = |m: Tensor<2, Bool>| {
        let yes = Tensor::<2, Int>::ones([p, 1], &device).equal_elem(1);
        Tensor::cat(vec![m, yes], 1)
    };
    let (rv, cv) = (
        with_dustbin(ref_valid.clone()),
        with_dustbin(src_valid.clone()),
    );
    let cell = rv
        .clone()
        .reshape([p, n, 1])
        .expand([p, n, n])
        .bool_and(cv.clone().reshape([p, 1, n]).expand([p, n, n]));
    let z = z.mask_fill(cell.bool_not(), MASKED);

    let count = |m: Tensor<2, Bool>| m.int().sum_dim(1).float().cast(dtype);
    let (nr, nc) = (count(ref_valid), count(src_valid));
    let empty = nr
        .clone()
        .equal_elem(0.0)
        .bool_or(nc.clone().equal_elem(0.0));
    let norm = (nr.clone() + nc.clone()).clamp_min(1.0).log().neg();
    let marginal = |valid: Tensor<2, Bool>, other: Tensor<2>| -> Tensor<2> {
        let slots = norm.clone().expand([p, k]);
        let dustbin = other.clamp_min(1.0).log() + norm.clone();
        Tensor::cat(vec![slots, dustbin], 1).mask_fill(valid.bool_not(), MASKED)
    };
    let log_mu = marginal(rv, nc);
    let log_nu = marginal(cv, nr);

    let mut u = full([p, n, 1], 0.0).reshape([p, n]);
    let mut v = u.clone();
    for _ in 0..iterations {
        let rows = z.clone() + v.clone().reshape([p, 1, n]);
        u = log_mu.clone() - log_sum_exp(rows, 2).reshape([p, n]);
        let cols = z.clone() + u.clone().reshape([p, n, 1]);
        v = log_nu.clone() - log_sum_exp(cols, 1).reshape([p, n]);
    }
    let q = z + u.reshape([p, n, 1]) + v.reshape([p, 1, n]) - norm.reshape([p, 1, 1]);
    q.mask_fill(empty.reshape([p, 1, 1]).expand([p, n, n]), MASKED)
}

/// Row and column top-k of `s` `[P, K, K]` above `threshold` (strict), combined with AND
/// (`mutual`) or OR, on valid pairs (facts §5.5 steps 2–3).
fn select_correspondences(
    config: &ModelConfig,
    s: Tensor<3>,
    ref_valid: Tensor<2, Bool>,
    src_valid: Tensor<2, Bool>,
) -> Tensor<3, Bool> {
    let r = &config.registration;
    let [p, k, _] = s.dims();
    let topk = r.topk as usize;
    let above = s.clone().greater_elem(r.confidence_threshold);
    let rows = top_k_mask(s.clone(), topk, 2).bool_and(above.clone());
    let cols = top_k_mask(s, topk, 1).bool_and(above);
    let hit = if r.mutual {
        rows.bool_and(cols)
    } else {
        rows.bool_or(cols)
    };
    let valid = ref_valid
        .reshape([p, k, 1])
        .expand([p, k, k])
        .bool_and(src_valid.reshape([p, 1, k]).expand([p, k, k]));
    hit.bool_and(valid)
}

/// Weighted Kabsch (facts §5.6) of a batch of problems `(ref points, src points, weights)`,
/// zero-padded to a common length with zero weights (as the original batches hypotheses):
/// `w̄ = max(w, 0) / (Σw + 1e-5)`, centroids, `H = Σ w̄ (y − ȳ)(x − x̄)ᵀ` in f64 tensors, the
/// rotation on the host, `t = x̄ − R ȳ`.
pub fn weighted_kabsch(
    problems: &[(&[Point], &[Point], &[f32])],
    device: &Device,
) -> Result<Vec<Transform>> {
    let b = problems.len();
    if b == 0 {
        return Ok(Vec::new());
    }
    let len = problems
        .iter()
        .map(|(x, y, w)| x.len().min(y.len()).min(w.len()))
        .max()
        .unwrap_or(0)
        .max(1);
    let (mut xs, mut ys, mut ws) = (
        vec![0f64; b * len * 3],
        vec![0f64; b * len * 3],
        vec![0f64; b * len],
    );
    for (i, (x, y, w)) in problems.iter().enumerate() {
        for (c, ((xp, yp), &wc)) in x.iter().zip(y.iter()).zip(w.iter()).enumerate() {
            let at = (i * len + c) * 3;
            for a in 0..3 {
                xs[at + a] = f64::from(xp[a]);
                ys[at + a] = f64::from(yp[a]);
            }
            ws[i * len + c] = f64::from(wc);
        }
    }
    let x = tensor_f64(xs, [b, len, 3], device);
    let y = tensor_f64(ys, [b, len, 3], device);
    let w = tensor_f64(ws, [b, len, 1], device);
    // Negative and NaN weights count 0 (`w > 0` is false for both).
    let w = w.clone().mask_fill(w.greater_elem(0.0).bool_not(), 0.0);
    let wn = w.clone() / (w.sum_dim(1).add_scalar(WEIGHT_EPS));
    let xc = (wn.clone() * x.clone()).sum_dim(1);
    let yc = (wn.clone() * y.clone()).sum_dim(1);
    let h = (y - yc.clone())
        .swap_dims(1, 2)
        .matmul(wn * (x - xc.clone()));
    let h = read_f64(h, "Kabsch H")?;
    let xc = read_f64(xc, "ref centroids")?;
    let yc = read_f64(yc, "src centroids")?;
    Ok((0..b)
        .map(|i| {
            let hi = &h[i * 9..(i + 1) * 9];
            let r = kabsch::rotation(&std::array::from_fn(|a| {
                std::array::from_fn(|b| hi[a * 3 + b])
            }));
            let mut t = IDENTITY;
            for a in 0..3 {
                let ry: f64 = (0..3).map(|c| r[a][c] * yc[i * 3 + c]).sum();
                let ta = xc[i * 3 + a] - ry;
                for c in 0..3 {
                    t[a][c] = r[a][c] as f32;
                }
                t[a][3] = if ta.is_finite() { ta as f32 } else { 0.0 };
            }
            t
        })
        .collect())
}

/// Whether each correspondence is an inlier of each transform: `‖x − (R y + t)‖₂ < radius`
/// (strict, f32), `[transforms][correspondences]`.
fn inlier_masks(
    transforms: &[Transform],
    ref_points: &[Point],
    src_points: &[Point],
    radius: f32,
    device: &Device,
) -> Result<Vec<Vec<bool>>> {
    let (b, c) = (transforms.len(), ref_points.len());
    if b == 0 || c == 0 {
        return Ok(vec![Vec::new(); b]);
    }
    let flat = |p: &[Point]| p.iter().flatten().copied().collect::<Vec<f32>>();
    let x = tensor_f32(flat(ref_points), [1, c, 3], device).expand([b, c, 3]);
    let y = tensor_f32(flat(src_points), [1, c, 3], device).expand([b, c, 3]);
    let rt: Vec<f32> = transforms
        .iter()
        .flat_map(|t| (0..3).flat_map(move |col| (0..3).map(move |row| t[row][col])))
        .collect();
    let tr: Vec<f32> = transforms
        .iter()
        .flat_map(|t| (0..3).map(|a| t[a][3]))
        .collect();
    let moved = y.matmul(tensor_f32(rt, [b, 3, 3], device)) + tensor_f32(tr, [b, 1, 3], device);
    let residual = (x - moved).square().sum_dim(2).sqrt().reshape([b, c]);
    let inside = read_bool(residual.lower_elem(radius), "inlier masks")?;
    Ok(inside.chunks_exact(c).map(<[bool]>::to_vec).collect())
}

/// Optimal transport and local-to-global registration of the patch pairs (facts §5.4–5.6):
/// `ref_patches`, `src_patches` are `P × K` fine indices of each cloud (`N_f` of that cloud
/// for padding). `alpha` is `optimal_transport.alpha`.
pub fn register(
    config: &ModelConfig,
    alpha: f32,
    clouds: [FineCloud<'_>; 2],
    ref_patches: &[u32],
    src_patches: &[u32],
) -> Result<Registration> {
    config.validate().map_err(ReferenceError::Config)?;
    let r = &config.registration;
    if r.correspondence_limit != 0 {
        return Err(input(
            "only correspondence_limit = 0 (no limit) is implemented".into(),
        ));
    }
    if !alpha.is_finite() {
        return Err(input(format!("optimal_transport.alpha = {alpha}")));
    }
    let k = config.matching.num_points_in_patch as usize;
    if ref_patches.len() != src_patches.len() || !ref_patches.len().is_multiple_of(k) {
        return Err(input(format!(
            "patch tables of {} and {} slots for K = {k}",
            ref_patches.len(),
            src_patches.len()
        )));
    }
    for (name, c) in ["ref", "src"].iter().zip(&clouds) {
        if let Some(i) = c
            .points
            .iter()
            .position(|p| !p.iter().all(|v| v.is_finite()))
        {
            return Err(input(format!("{name} fine point {i} is not finite")));
        }
    }
    let (w0, w1) = (clouds[0].feats.dims()[1], clouds[1].feats.dims()[1]);
    if w0 != w1 {
        return Err(input(format!("fine features of widths {w0} and {w1}")));
    }
    let device = clouds[0].feats.device();
    let p = ref_patches.len() / k;
    let (scores, log_assignment, assignment, correspondences) = if p == 0 {
        (Vec::new(), Vec::new(), Vec::new(), Vec::new())
    } else {
        let (ref_feats, ref_valid) = gather_patches(&clouds[0], ref_patches, k)?;
        let (src_feats, src_valid) = gather_patches(&clouds[1], src_patches, k)?;
        let rv = tensor_bool(ref_valid, [p, k], &device);
        let cv = tensor_bool(src_valid, [p, k], &device);
        let c = patch_scores(ref_feats, src_feats);
        let iterations = config.matching.num_sinkhorn_iterations as usize;
        let q = optimal_transport(c.clone(), rv.clone(), cv.clone(), alpha, iterations);
        let valid = rv
            .clone()
            .reshape([p, k, 1])
            .expand([p, k, k])
            .bool_and(cv.clone().reshape([p, 1, k]).expand([p, k, k]));
        let s = q
            .clone()
            .slice([0..p, 0..k, 0..k])
            .exp()
            .mask_fill(valid.bool_not(), 0.0)
            .cast(DType::F32);
        let corr = select_correspondences(config, s.clone(), rv, cv);
        (
            read_f32(c, "patch scores")?,
            read_f32(q, "log-assignment")?,
            read_f32(s, "assignment")?,
            read_bool(corr, "correspondences")?,
        )
    };

    // Dense correspondences, row-major over (p, i, j), and the chunk of each pair.
    let point = |cloud: &FineCloud<'_>, slot: u32| cloud.points[slot as usize];
    let (mut ref_points, mut src_points, mut corr_scores) = (Vec::new(), Vec::new(), Vec::new());
    let mut chunks = Vec::new();
    for pair in 0..p {
        let start = ref_points.len();
        for cell in 0..k * k {
            let at = pair * k * k + cell;
            if correspondences[at] {
                let (i, j) = (cell / k, cell % k);
                ref_points.push(point(&clouds[0], ref_patches[pair * k + i]));
                src_points.push(point(&clouds[1], src_patches[pair * k + j]));
                corr_scores.push(assignment[at]);
            }
        }
        let end = ref_points.len();
        if end > start && end - start >= r.correspondence_threshold as usize {
            chunks.push((start, end));
        }
    }

    // Hypotheses: one weighted Kabsch per kept chunk, scored by inliers over all.
    let problems: Vec<(&[Point], &[Point], &[f32])> = chunks
        .iter()
        .map(|&(s, e)| (&ref_points[s..e], &src_points[s..e], &corr_scores[s..e]))
        .collect();
    let locals = weighted_kabsch(&problems, &device)?;
    let radius = r.acceptance_radius;
    let masks = inlier_masks(&locals, &ref_points, &src_points, radius, &device)?;
    let hypotheses: Vec<Hypothesis> = chunks
        .iter()
        .zip(&locals)
        .zip(&masks)
        .map(|((&chunk, &transform), mask)| Hypothesis {
            chunk,
            transform,
            inliers: mask.iter().filter(|&&m| m).count() as u32,
        })
        .collect();
    let mut best: Option<&Hypothesis> = None;
    for h in &hypotheses {
        if best.is_none_or(|b| h.inliers > b.inliers) {
            best = Some(h);
        }
    }
    let (seed, inliers) = match best {
        Some(h) => (h.transform, h.inliers),
        None => {
            let all = [(&ref_points[..], &src_points[..], &corr_scores[..])];
            let t = weighted_kabsch(&all, &device)?[0];
            let mask = &inlier_masks(&[t], &ref_points, &src_points, radius, &device)?[0];
            (t, mask.iter().filter(|&&m| m).count() as u32)
        }
    };

    // Refinement on the inlier-masked original scores.
    let solves = 1 + (r.num_refinement_steps as usize).saturating_sub(1);
    let mut transform = seed;
    let mut refinements = Vec::with_capacity(solves);
    for _ in 0..solves {
        let mask = &inlier_masks(&[transform], &ref_points, &src_points, radius, &device)?[0];
        let w: Vec<f32> = corr_scores
            .iter()
            .zip(mask.iter().chain(std::iter::repeat(&false)))
            .map(|(&s, &m)| if m { s } else { 0.0 })
            .collect();
        transform = weighted_kabsch(&[(&ref_points, &src_points, &w)], &device)?[0];
        refinements.push(transform);
    }
    Ok(Registration {
        k,
        scores,
        log_assignment,
        assignment,
        correspondences,
        ref_points,
        src_points,
        corr_scores,
        hypotheses,
        refinements,
        transform,
        inliers,
    })
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Bool, DType, Distribution, Tensor};

    use super::{MASKED, optimal_transport, optimal_transport_f32};
    use crate::reference::select::{read_f64, tensor_bool};
    use crate::reference::{autodiff_device, plain_device};

    const P: usize = 5;
    const K: usize = 7;

    /// Slot validity with a partly padded pair and a pair without any valid src slot.
    fn validity(device: &burn::tensor::Device) -> (Tensor<2, Bool>, Tensor<2, Bool>) {
        let rv: Vec<bool> = (0..P * K).map(|i| i % K < K - (i / K) % 3).collect();
        let cv: Vec<bool> = (0..P * K).map(|i| i / K != 3 && i % K != 2).collect();
        (
            tensor_bool(rv, [P, K], device),
            tensor_bool(cv, [P, K], device),
        )
    }

    fn read(q: Tensor<3>) -> Vec<f64> {
        read_f64(q.cast(DType::F64), "Q").unwrap()
    }

    /// The f32 iteration agrees with the f64 one cell by cell, masks included.
    #[test]
    fn f32_transport_agrees_with_f64() {
        let device = plain_device();
        let scores = Tensor::<3>::random([P, K, K], Distribution::Uniform(-3.0, 3.0), &device);
        let (rv, cv) = validity(&device);
        let q64 = read(optimal_transport(
            scores.clone(),
            rv.clone(),
            cv.clone(),
            0.7,
            100,
        ));
        let q32 = read(optimal_transport_f32(scores, rv, cv, 0.7, 100));
        let mut finite = 0;
        for (a, b) in q32.iter().zip(&q64) {
            if *b == MASKED {
                assert_eq!(*a, f64::from(MASKED as f32));
            } else {
                finite += 1;
                assert!((a - b).abs() <= 1e-4 * b.abs().max(1.0), "{a} vs {b}");
            }
        }
        assert!(finite > P * K * K / 2, "{finite} unmasked cells");
    }

    /// The autodiff gradient of a weighted sum of Q with respect to the scores matches central
    /// finite differences of the f64 transport.
    #[test]
    fn transport_gradient_matches_finite_differences() {
        let plain = plain_device();
        let scores = Tensor::<3>::random([P, K, K], Distribution::Uniform(-2.0, 2.0), &plain);
        let weights =
            Tensor::<3>::random([P, K + 1, K + 1], Distribution::Uniform(-1.0, 1.0), &plain);
        let (rv, cv) = validity(&plain);
        let values = scores.clone().try_into_vec_as::<f32>().unwrap();
        let w = read(weights.clone());
        // The loss ignores the cells of masked rows and columns (about −1e12, constant).
        let loss = |s: &[f32]| -> f64 {
            let t = Tensor::<3>::from_floats(
                burn::tensor::TensorData::new(s.to_vec(), [P, K, K]),
                &plain,
            );
            let q = read(optimal_transport(t, rv.clone(), cv.clone(), 0.5, 100));
            q.iter()
                .zip(&w)
                .filter(|(q, _)| **q > -1e11)
                .map(|(q, w)| q * w)
                .sum()
        };

        let device = autodiff_device();
        let s = Tensor::<3>::from_floats(
            burn::tensor::TensorData::new(values.clone(), [P, K, K]),
            &device,
        )
        .require_grad();
        let (arv, acv) = validity(&device);
        for q_fn in [optimal_transport, optimal_transport_f32] {
            let q = q_fn(s.clone(), arv.clone(), acv.clone(), 0.5, 100).cast(DType::F32);
            let keep = q.clone().greater_elem(-1e11).float();
            let w = Tensor::<3>::from_floats(
                burn::tensor::TensorData::new(
                    weights.clone().try_into_vec_as::<f32>().unwrap(),
                    [P, K + 1, K + 1],
                ),
                &device,
            );
            let grads = (q * keep * w).sum().backward();
            let g = s.grad(&grads).unwrap().try_into_vec_as::<f32>().unwrap();
            let h = 1e-2f32;
            let mut checked = 0;
            for i in (0..P * K * K).step_by(3) {
                let (mut up, mut down) = (values.clone(), values.clone());
                up[i] += h;
                down[i] -= h;
                let fd = (loss(&up) - loss(&down)) / f64::from(up[i] - down[i]);
                let got = f64::from(g[i]);
                assert!(
                    (got - fd).abs() <= 2e-3 * fd.abs().max(0.1),
                    "cell {i}: {got} vs {fd}"
                );
                checked += 1;
            }
            assert!(checked > 50);
        }
    }
}
