//! The point matching loss (facts §6.3) through the learnable log-domain optimal transport
//! (facts §5.4), fused on the host with its own backward pass.
//!
//! The tensor form ([`crate::reference::registration::optimal_transport_f32`] followed by
//! [`super::loss::point_matching_loss`]) records about ten tensor operations per half
//! iteration on the autodiff device: 100 iterations over `[P, K+1, K+1]` keep gigabytes of
//! intermediates alive for the backward pass. Here each patch pair is solved in a buffer that
//! fits in the L1 cache; the backward pass is the exact reverse-mode derivative of the same
//! iteration, recomputing the softmax weights from the per-iteration potentials `u^t`, `v^t`
//! (the only values kept: `2 (K+1)` per iteration and pair).
//!
//! With `z` the scores bordered by the dustbin score α, `a`, `b` the log marginals (valid slots
//! `−log(n_r + n_c)`, dustbins `log n_c − log(n_r + n_c)`, `log n_r − log(n_r + n_c)`):
//!
//! - `u^t_i = a_i − LSE_j(z_ij + v^{t−1}_j)`, `v^t_j = b_j − LSE_i(z_ij + u^t_i)`, `v^0 = 0`;
//! - `log Q_ij = z_ij + u^T_i + v^T_j + log(n_r + n_c)`;
//! - `L = −Σ_{labelled} log Q_ij / #labelled`.
//!
//! Backward, with `P^t_ij = exp(z_ij + u^t_i + v^t_j − b_j)` (the column softmax of the `v^t`
//! update) and `R^t_ij = exp(z_ij + v^{t−1}_j + u^t_i − a_i)` (the row softmax of `u^t`): from
//! `ḡz = ḡQ`, `ḡu = Σ_j ḡQ`, `ḡv = Σ_i ḡQ`, for `t = T … 1`: `ḡz −= ḡv_j P^t_ij`,
//! `ḡu_i −= Σ_j ḡv_j P^t_ij`; then `ḡz −= ḡu_i R^t_ij`, `ḡv_j ← −Σ_i ḡu_i R^t_ij`. Invalid slots
//! are left out of the solve: in the tensor form their cells hold −10¹² and carry no mass nor
//! gradient. A pair without a valid slot on either side has `log Q = −10¹²` everywhere (no
//! gradient), as in the tensor form.
//!
//! The exponentials are the engine's branch-free `exp_nonpositive` (their arguments are log
//! softmax weights, ≤ 0 up to rounding), so the loops vectorise. Equivalence with the tensor
//! form is tested in `tests/all/sinkhorn.rs`.

use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

use speal_core::registration::optimal_transport::exp_nonpositive as exp;

use crate::reference::registration::MASKED;

/// Inputs of the fused point matching loss, all `[P, K, K]` / `[P, K]` / `[P, K+1, K+1]` row
/// major.
#[derive(Debug, Clone, Copy)]
pub struct FusedInputs<'a> {
    /// Patch-pair scores `[P, K, K]`.
    pub scores: &'a [f32],
    /// Reference slot validity `[P, K]`.
    pub ref_valid: &'a [bool],
    /// Source slot validity `[P, K]`.
    pub src_valid: &'a [bool],
    /// Labelled cells `[P, K+1, K+1]` (from [`super::loss::point_matching_labels`]).
    pub labels: &'a [bool],
    /// Patch size `K`.
    pub k: usize,
    /// The dustbin score α.
    pub alpha: f32,
    /// Sinkhorn iterations.
    pub iterations: usize,
}

/// The loss value and its gradients.
#[derive(Debug, Clone, PartialEq)]
pub struct FusedLoss {
    /// `L` (f64 sum of the labelled cells, divided by their count).
    pub loss: f64,
    /// `∂L/∂scores` `[P, K, K]`.
    pub grad_scores: Vec<f32>,
    /// `∂L/∂α`.
    pub grad_alpha: f64,
    /// The log assignment `log Q` `[P, K+1, K+1]`, as the tensor form returns it.
    pub log_q: Vec<f32>,
}

/// Why the fused loss refused its inputs.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FusedError {
    /// The slices do not describe `[P, K, K]` scores.
    #[error("fused point matching: {0}")]
    Shape(String),
    /// No cell is labelled.
    #[error("point matching: no labelled cell")]
    NoLabel,
}

/// Lanes of the vectorised loops: independent accumulators, so that the compiler keeps them
/// in SIMD registers (a single float accumulator is a serial dependency chain).
const LANES: usize = 8;

/// `LSE(row + shift)` of one line: `max + ln Σ exp(x − max)`; `tmp` receives `row + shift`.
#[inline]
fn lse(row: &[f32], shift: &[f32], tmp: &mut [f32]) -> f32 {
    let mut top = [f32::NEG_INFINITY; LANES];
    let mut t_chunks = tmp.chunks_exact_mut(LANES);
    let mut r_chunks = row.chunks_exact(LANES);
    let mut s_chunks = shift.chunks_exact(LANES);
    for ((t, r), s) in (&mut t_chunks).zip(&mut r_chunks).zip(&mut s_chunks) {
        for ((tl, topl), (&rl, &sl)) in t.iter_mut().zip(&mut top).zip(r.iter().zip(s)) {
            *tl = rl + sl;
            *topl = topl.max(*tl);
        }
    }
    let mut peak = top.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for ((t, &r), &s) in t_chunks
        .into_remainder()
        .iter_mut()
        .zip(r_chunks.remainder())
        .zip(s_chunks.remainder())
    {
        *t = r + s;
        peak = peak.max(*t);
    }
    let mut acc = [0.0f32; LANES];
    let mut chunks = tmp.chunks_exact(LANES);
    for t in &mut chunks {
        for (a, &tl) in acc.iter_mut().zip(t) {
            *a += exp(tl - peak);
        }
    }
    let mut sum: f32 = acc.iter().sum();
    for &t in chunks.remainder() {
        sum += exp(t - peak);
    }
    peak + sum.ln()
}

/// `out_i −= w_i`, `acc_i −= w_i` with `w_i = g · exp(line_i + shift_i + c)`, over one line.
#[inline]
fn backprop_line(line: &[f32], shift: &[f32], c: f32, g: f32, out: &mut [f32], acc: &mut [f32]) {
    for (((&z, &s), o), a) in line
        .iter()
        .zip(shift)
        .zip(out.iter_mut())
        .zip(acc.iter_mut())
    {
        let w = g * exp(z + s + c);
        *o -= w;
        *a -= w;
    }
}

/// One patch pair, compacted to its valid rows and columns plus the dustbins.
struct Pair {
    /// Reference slot of each compact row (the last row is the dustbin).
    rows: Vec<usize>,
    /// Source slot of each compact column (the last column is the dustbin).
    cols: Vec<usize>,
    /// `z` `[m, n]` and its transpose.
    z: Vec<f32>,
    zt: Vec<f32>,
    a: Vec<f32>,
    b: Vec<f32>,
    /// `log(n_r + n_c)`.
    log_total: f32,
}

fn compact(input: &FusedInputs<'_>, p: usize) -> Option<Pair> {
    let k = input.k;
    let rows: Vec<usize> = (0..k).filter(|&i| input.ref_valid[p * k + i]).collect();
    let cols: Vec<usize> = (0..k).filter(|&j| input.src_valid[p * k + j]).collect();
    if rows.is_empty() || cols.is_empty() {
        return None;
    }
    let (nr, nc) = (rows.len(), cols.len());
    let (m, n) = (nr + 1, nc + 1);
    let scores = &input.scores[p * k * k..(p + 1) * k * k];
    let mut z = vec![input.alpha; m * n];
    for (ci, &i) in rows.iter().enumerate() {
        for (cj, &j) in cols.iter().enumerate() {
            z[ci * n + cj] = scores[i * k + j];
        }
    }
    let mut zt = vec![0.0; m * n];
    for i in 0..m {
        for j in 0..n {
            zt[j * m + i] = z[i * n + j];
        }
    }
    let log_total = ((nr + nc) as f32).ln();
    let mut a = vec![-log_total; m];
    a[nr] = (nc as f32).ln() - log_total;
    let mut b = vec![-log_total; n];
    b[nc] = (nr as f32).ln() - log_total;
    let mut rows = rows;
    rows.push(k);
    let mut cols = cols;
    cols.push(k);
    Some(Pair {
        rows,
        cols,
        z,
        zt,
        a,
        b,
        log_total,
    })
}

/// What one pair contributes: the labelled sum of `log Q`, `log Q` itself, the scores'
/// gradient `[K, K]` (scaled by `scale` = −1 / #labelled) and α's.
struct PairOut {
    labelled_sum: f64,
    log_q: Vec<f32>,
    grad: Vec<f32>,
    grad_alpha: f64,
}

fn solve(input: &FusedInputs<'_>, p: usize, scale: f32) -> PairOut {
    let k = input.k;
    let nn = (k + 1) * (k + 1);
    let labels = &input.labels[p * nn..(p + 1) * nn];
    let mut out = PairOut {
        labelled_sum: 0.0,
        log_q: vec![MASKED as f32; nn],
        grad: vec![0.0; k * k],
        grad_alpha: 0.0,
    };
    let Some(pair) = compact(input, p) else {
        out.labelled_sum = labels.iter().filter(|&&l| l).count() as f64 * MASKED;
        return out;
    };
    let (m, n) = (pair.rows.len(), pair.cols.len());
    let t_max = input.iterations;
    // Potentials after each iteration: us[t] = u^{t+1}, vs[t] = v^{t+1}.
    let mut us = vec![0.0f32; t_max * m];
    let mut vs = vec![0.0f32; t_max * n];
    let mut tmp = vec![0.0f32; m.max(n)];
    let (mut u, mut v) = (vec![0.0f32; m], vec![0.0f32; n]);
    for t in 0..t_max {
        for (i, ui) in u.iter_mut().enumerate() {
            *ui = pair.a[i] - lse(&pair.z[i * n..(i + 1) * n], &v, &mut tmp[..n]);
        }
        for (j, vj) in v.iter_mut().enumerate() {
            *vj = pair.b[j] - lse(&pair.zt[j * m..(j + 1) * m], &u, &mut tmp[..m]);
        }
        us[t * m..(t + 1) * m].copy_from_slice(&u);
        vs[t * n..(t + 1) * n].copy_from_slice(&v);
    }
    let zero_v = vec![0.0f32; n];

    // log Q on the compact cells, scattered to [K+1, K+1]; the seed gradient.
    let mut gz = vec![0.0f32; m * n];
    let mut gu = vec![0.0f32; m];
    let mut gv = vec![0.0f32; n];
    for (ci, &i) in pair.rows.iter().enumerate() {
        for (cj, &j) in pair.cols.iter().enumerate() {
            let q = pair.z[ci * n + cj] + u[ci] + v[cj] + pair.log_total;
            out.log_q[i * (k + 1) + j] = q;
            if labels[i * (k + 1) + j] {
                out.labelled_sum += f64::from(q);
                gz[ci * n + cj] = scale;
                gu[ci] += scale;
                gv[cj] += scale;
            }
        }
    }
    // Labelled cells outside the compact pair (invalid slots) hold −10¹² and no gradient.
    for (idx, &l) in labels.iter().enumerate() {
        let (i, j) = (idx / (k + 1), idx % (k + 1));
        let inside =
            (i == k || input.ref_valid[p * k + i]) && (j == k || input.src_valid[p * k + j]);
        if l && !inside {
            out.labelled_sum += MASKED;
        }
    }

    // Reverse the iterations. The column updates accumulate in the transposed layout `gzt`,
    // so that both inner loops run over contiguous memory.
    let mut gzt = vec![0.0f32; m * n];
    let mut w_col = vec![0.0f32; n];
    for t in (0..t_max).rev() {
        let u = &us[t * m..(t + 1) * m];
        let v = &vs[t * n..(t + 1) * n];
        // v^t_j = b_j − LSE_i(z_ij + u^t_i): column softmax P^t.
        for (j, (&g, (&vj, &bj))) in gv.iter().zip(v.iter().zip(&pair.b)).enumerate() {
            if g != 0.0 {
                let col = &pair.zt[j * m..(j + 1) * m];
                let out = &mut gzt[j * m..(j + 1) * m];
                backprop_line(col, u, vj - bj, g, out, &mut gu);
            }
        }
        // u^t_i = a_i − LSE_j(z_ij + v^{t−1}_j): row softmax R^t.
        let v_prev: &[f32] = if t == 0 {
            &zero_v
        } else {
            &vs[(t - 1) * n..t * n]
        };
        w_col.iter_mut().for_each(|x| *x = 0.0);
        for (i, (&g, (&ui, &ai))) in gu.iter().zip(u.iter().zip(&pair.a)).enumerate() {
            if g != 0.0 {
                let row = &pair.z[i * n..(i + 1) * n];
                let out = &mut gz[i * n..(i + 1) * n];
                backprop_line(row, v_prev, ui - ai, g, out, &mut w_col);
            }
        }
        gu.iter_mut().for_each(|x| *x = 0.0);
        gv.copy_from_slice(&w_col);
    }
    for i in 0..m {
        for j in 0..n {
            gz[i * n + j] += gzt[j * m + i];
        }
    }

    // Scatter: real cells to the scores, dustbin cells to α.
    let (dr, dc) = (m - 1, n - 1);
    for ci in 0..m {
        for cj in 0..n {
            let g = gz[ci * n + cj];
            if ci == dr || cj == dc {
                out.grad_alpha += f64::from(g);
            } else {
                out.grad[pair.rows[ci] * k + pair.cols[cj]] = g;
            }
        }
    }
    out
}

/// The fused point matching loss of `input` (see the module documentation).
pub fn fused_point_matching(input: &FusedInputs<'_>) -> Result<FusedLoss, FusedError> {
    let k = input.k;
    if k == 0 || !input.scores.len().is_multiple_of(k * k) {
        return Err(FusedError::Shape(format!(
            "{} scores for patches of {k}",
            input.scores.len()
        )));
    }
    let p = input.scores.len() / (k * k);
    if input.ref_valid.len() != p * k
        || input.src_valid.len() != p * k
        || input.labels.len() != p * (k + 1) * (k + 1)
    {
        return Err(FusedError::Shape(format!(
            "{p} patch pairs of {k}: {} / {} validity flags, {} labels",
            input.ref_valid.len(),
            input.src_valid.len(),
            input.labels.len()
        )));
    }
    let count = input.labels.iter().filter(|&&l| l).count();
    if count == 0 {
        return Err(FusedError::NoLabel);
    }
    let scale = -1.0 / count as f32;
    let pairs: Vec<PairOut> = (0..p)
        .into_par_iter()
        .map(|b| solve(input, b, scale))
        .collect();
    let mut out = FusedLoss {
        loss: 0.0,
        grad_scores: Vec::with_capacity(p * k * k),
        grad_alpha: 0.0,
        log_q: Vec::with_capacity(p * (k + 1) * (k + 1)),
    };
    let mut sum = 0.0;
    for pair in pairs {
        sum += pair.labelled_sum;
        out.grad_scores.extend_from_slice(&pair.grad);
        out.log_q.extend_from_slice(&pair.log_q);
        out.grad_alpha += pair.grad_alpha;
    }
    out.loss = -sum / count as f64;
    Ok(out)
}

/// The fused loss as a `[1]` tensor on the graph: its value is `L` and its gradients are
/// `∂L/∂scores` and `∂L/∂α` (`Σ scores·ḡ + α·ḡ_α`, shifted by a detached constant to `L`).
pub fn attach(scores: Tensor<3>, alpha: Tensor<1>, fused: &FusedLoss) -> Tensor<1> {
    let device = scores.device();
    let shape = scores.dims();
    let g = Tensor::<3>::from_data(TensorData::new(fused.grad_scores.clone(), shape), &device);
    let ga = fused.grad_alpha as f32;
    let surrogate = (scores * g).sum() + alpha.mul_scalar(ga);
    let value = Tensor::<1>::from_data(TensorData::new(vec![fused.loss as f32], [1]), &device);
    surrogate.clone() - surrogate.detach() + value
}
