//! Patch score matrices and the learnable log-domain optimal transport (facts §5.4, §8 items
//! 29–30).
//!
//! For one patch pair with K slots per patch, C = F_ref F_srcᵀ / sqrt(c) (K × K) is padded to the
//! (K+1) × (K+1) matrix Z: the whole extra column and row (corner included) hold the learnable
//! α, and every cell of an invalid row or column is −1e12. With n_r, n_c the valid rows and
//! columns, norm = −log(n_r + n_c) and the log marginals are
//! log μ = (norm, …, norm, log n_c + norm), log ν = (norm, …, norm, log n_r + norm), −1e12 on
//! invalid slots. Starting from u = v = 0, each iteration sets
//! u_i = log μ_i − LSE_j(Z_ij + v_j), then v_j = log ν_j − LSE_i(Z_ij + u_i); the output is the
//! log-assignment Q = Z + u + v − norm.
//!
//! Two ways to compute it ([`SinkhornMode`]):
//! * [`SinkhornMode::Log`]: the iteration above, literally (2·(K+1)² exp per iteration), with the
//!   potentials, sums and exps in f64. In f32 (as in the original) potentials of magnitude 5–10
//!   carry an absolute rounding error of ~5e−7 per update, which on slowly converging pairs (e.g.
//!   patches with one valid point) accumulates over the 100 iterations to ~1e−4 in Q; in f64 this
//!   mode is the reference the fast path is checked against.
//! * [`SinkhornMode::Fast`]: the same iteration in the exp domain, with the marginals scaled by
//!   n_r + n_c (μ′ = (1, …, 1, n_c), ν′ = (1, …, 1, n_r)). The kernel 𝒦_ij = exp(Z_ij + U_i + V_j)
//!   carries absorbed potentials U, V (f64), the f32 scalings a, b the rest:
//!   u_i = U_i + log a_i + norm, v_j = V_j + log b_j, so Q_ij = Z_ij + U_i + log a_i + V_j +
//!   log b_j and exp(Q_ij) = 𝒦_ij a_i b_j. Each iteration is two matrix–vector products,
//!   a = μ′ / (𝒦 b), then b = ν′ / (𝒦ᵀ a). It starts from U_i = −max_j Z_ij, V = 0, b = 1, the
//!   kernel entries computed once by a vectorisable exp (within 2 ulp) of the exactly split
//!   difference Z_ij − max_j Z_ij.
//!
//! Precision of the exp domain (why it needs no range limit):
//! * a scaling that leaves [2^−30, 2^30] is absorbed: that line's potential is recomputed exactly
//!   by the log-domain update (an LSE over Z in f64), its scaling set to 1 and its kernel line
//!   re-exponentiated from Z in f64. The kernel thus tracks the plan wherever it matters, so any
//!   spread of scores works (the property tests go to ±300);
//! * a kernel entry that is not a normal f32 is below 2^−126; times a scaling ≤ 2^30 it adds less
//!   than 2^−80 per entry to a line sum that is at least 2^−30 (the scaling of that line is in its
//!   window), a relative 2^−50 even for 2^16 entries and even where the FPU flushes subnormals;
//! * the iteration stops early only when b comes out bit-identical to the previous iteration with
//!   nothing absorbed: the state is then a fixed point of the f32 iteration, every further
//!   iteration would reproduce it, and the result equals the full iteration count's;
//! * Q is assembled in f64 from the potentials and rounded once.
//!
//! A non-finite score on a valid cell or a non-finite α sends the pair to the log domain
//! (reported as [`OtPath::Log`] with `fallback: true`).
//!
//! Agreement, checked by the property tests: |Q_fast − Q_log| ≤ 1e−5·max(1, |Q_log|) on valid
//! cells (rows and columns valid, dustbins included), and |exp(Q_fast) − exp(Q_log)| ≤ 1e−5 on
//! the K × K block that registration selects from; measured worst 5e−7 on both golden cases
//! and on them with scores scaled up to 30×. Masked cells are about −1e12 in both modes.

use crate::error::{Error, Result};
use crate::linalg::{MatMut, MatRef, gemm};
use crate::model::Weights;

/// The score of masked cells (the original's `inf = 1e12`, negated).
pub const MASKED: f32 = -1e12;

/// Smallest scaling a_i, b_j the exp domain keeps before absorbing the line: 2^−30 (module
/// docs).
const SCALE_MIN: f32 = f32::from_bits((127 - 30) << 23);
/// Largest scaling a_i, b_j the exp domain keeps before absorbing the line: 2^30.
const SCALE_MAX: f32 = f32::from_bits((127 + 30) << 23);

/// Vectors of length K + 1 the transport needs in its scratch (see [`OtScratch::vectors`]).
pub const VECTORS: usize = 6;

/// How the Sinkhorn iteration is computed (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SinkhornMode {
    /// The log-domain iteration of the facts, literally, in f64 (module docs).
    Log,
    /// The exp-domain iteration (module docs); a pair with a non-finite score or α falls back to
    /// [`SinkhornMode::Log`]. The default.
    #[default]
    Fast,
}

/// Which computation produced a patch pair's log-assignment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OtPath {
    /// Log domain; `fallback` when [`SinkhornMode::Fast`] was asked for but a score or α was not
    /// finite.
    Log {
        /// Whether this was a fallback from the exp domain.
        fallback: bool,
    },
    /// Exp domain, with the iterations actually computed (fewer than asked for only at a fixed
    /// point, see the module docs).
    Exp {
        /// Iterations computed.
        iterations: u32,
    },
    /// A patch without valid slots on one side: no valid cell, Q = −1e12 everywhere, exp(Q) = 0
    /// (the original would produce −inf and NaN there; a non-empty superpoint always has a
    /// valid slot, so the pipeline never meets this case).
    Empty,
}

/// One patch pair's transport problem.
#[derive(Debug, Clone, Copy)]
pub struct OtProblem<'a> {
    /// C = F_ref F_srcᵀ / sqrt(c), K × K row-major (rows: ref slots, columns: src slots).
    pub scores: &'a [f32],
    /// Validity of the K ref slots (rows).
    pub ref_valid: &'a [bool],
    /// Validity of the K src slots (columns).
    pub src_valid: &'a [bool],
    /// The learnable dustbin score α.
    pub alpha: f32,
    /// Sinkhorn iterations (the configuration's `num_sinkhorn_iterations`).
    pub iterations: u32,
}

/// Scratch of the transport, sized for K slots.
#[derive(Debug)]
pub struct OtScratch<'a> {
    /// The exp-domain kernel, (K+1)².
    pub kernel: &'a mut [f32],
    /// Its transpose, (K+1)².
    pub kernel_t: &'a mut [f32],
    /// [`VECTORS`] · (K+1) (f64 for the log domain; the exp domain uses them as twice as many
    /// f32).
    pub vectors: &'a mut [f64],
}

/// The learnable α of a model (`optimal_transport.alpha`, facts §8 item 4).
///
/// A non-finite α is refused with [`Error::InvalidConfig`] naming `optimal_transport.alpha`.
pub fn alpha(weights: &Weights<'_>) -> Result<f32> {
    weights
        .alpha
        .scalar()
        .filter(|a| a.is_finite())
        .ok_or(Error::InvalidConfig {
            field: "optimal_transport.alpha",
        })
}

/// C = F_ref F_srcᵀ / sqrt(c) for the gathered patch features `ref_feats`, `src_feats`
/// (K × c each, row-major; padded slots hold zero rows) into `out` (K × K), facts §5.4, §8
/// item 29. The division follows the product, as in the original. `pack` is the GEMM's
/// packing scratch.
pub fn patch_scores(
    ref_feats: &[f32],
    src_feats: &[f32],
    k: usize,
    c: usize,
    out: &mut [f32],
    pack: &mut [f32],
) -> Result<()> {
    let a = MatRef::row_major(ref_feats, k, c).ok_or(Error::Internal)?;
    let b = MatRef::row_major(src_feats, k, c).ok_or(Error::Internal)?;
    let out = out.get_mut(..k * k).ok_or(Error::Internal)?;
    let mut m = MatMut::row_major(out, k, k).ok_or(Error::Internal)?;
    if !gemm(1.0, a, b.t(), 0.0, &mut m, pack) {
        return Err(Error::Internal);
    }
    let scale = libm::sqrtf(c as f32);
    for x in out.iter_mut() {
        *x /= scale;
    }
    Ok(())
}

/// Solves one patch pair's transport: writes Q ((K+1)², row-major, dustbins last) into `q`
/// and exp(Q) of the K × K block into `s` (0 on invalid cells). Fails with
/// [`Error::Internal`] when a slice length disagrees with K = `problem.ref_valid.len()`.
pub fn optimal_transport(
    mode: SinkhornMode,
    problem: &OtProblem<'_>,
    scratch: &mut OtScratch<'_>,
    q: &mut [f32],
    s: &mut [f32],
) -> Result<OtPath> {
    let k = problem.ref_valid.len();
    let n = k + 1;
    let ok = problem.src_valid.len() == k
        && problem.scores.len() == k * k
        && q.len() == n * n
        && s.len() == k * k
        && scratch.kernel.len() == n * n
        && scratch.kernel_t.len() == n * n
        && scratch.vectors.len() == VECTORS * n;
    if !ok {
        return Err(Error::Internal);
    }
    let nr = problem.ref_valid.iter().filter(|&&v| v).count();
    let nc = problem.src_valid.iter().filter(|&&v| v).count();
    if nr == 0 || nc == 0 {
        q.fill(MASKED);
        s.fill(0.0);
        return Ok(OtPath::Empty);
    }
    let m = Marginals::new(nr, nc);
    // Zero iterations leave u = v = 0: nothing for the exp domain to speed up.
    let fast = mode == SinkhornMode::Fast && problem.iterations > 0;
    if fast && let Some(iterations) = exp_domain(problem, &m, scratch, q, s) {
        return Ok(OtPath::Exp { iterations });
    }
    log_domain(problem, &m, scratch.vectors, q, s);
    Ok(OtPath::Log { fallback: fast })
}

/// Valid rows n_r and columns n_c of one problem (both ≥ 1).
struct Marginals {
    /// n_r.
    rows: usize,
    /// n_c.
    cols: usize,
}

impl Marginals {
    fn new(rows: usize, cols: usize) -> Marginals {
        Marginals { rows, cols }
    }
}

/// Whether row/column slot `i` of the padded matrix is valid (the dustbin slot always is).
fn valid(mask: &[bool], i: usize) -> bool {
    mask.get(i).copied().unwrap_or(true)
}

/// Z_ij of the padded, masked score matrix.
fn z(p: &OtProblem<'_>, i: usize, j: usize) -> f32 {
    let k = p.ref_valid.len();
    if !(valid(p.ref_valid, i) && valid(p.src_valid, j)) {
        MASKED
    } else if i == k || j == k {
        p.alpha
    } else {
        p.scores[i * k + j]
    }
}

/// Row i of Z into `out` (K + 1 entries).
fn z_row(p: &OtProblem<'_>, i: usize, out: &mut [f32]) {
    let k = p.ref_valid.len();
    if !valid(p.ref_valid, i) {
        out.fill(MASKED);
        return;
    }
    let (head, dustbin) = out.split_at_mut(k);
    dustbin[0] = p.alpha;
    if i == k {
        for (x, &ok) in head.iter_mut().zip(p.src_valid) {
            *x = if ok { p.alpha } else { MASKED };
        }
    } else {
        let scores = &p.scores[i * k..(i + 1) * k];
        for ((x, &c), &ok) in head.iter_mut().zip(scores).zip(p.src_valid) {
            *x = if ok { c } else { MASKED };
        }
    }
}

/// `out = inᵀ` for n × n row-major matrices, in tiles.
fn transpose(input: &[f32], out: &mut [f32], n: usize) {
    const TILE: usize = 16;
    for i0 in (0..n).step_by(TILE) {
        for j0 in (0..n).step_by(TILE) {
            for i in i0..(i0 + TILE).min(n) {
                for j in j0..(j0 + TILE).min(n) {
                    out[j * n + i] = input[i * n + j];
                }
            }
        }
    }
}

/// e^x for x ≤ 0, branch-free so that a loop over a row vectorises: x = k ln 2 + r with
/// k = round(x / ln 2) and |r| ≤ ln 2 / 2 (Cody–Waite split of ln 2), e^r by its degree-7
/// Taylor polynomial (truncation below 6e−9 relative), scaled by 2^k through the exponent bits.
/// Within 2 ulp of the exact value for x ≥ −87; 0 below (where e^x is not a normal f32), and
/// for NaN.
#[inline]
pub fn exp_nonpositive(x: f32) -> f32 {
    const LOG2E: f32 = core::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4; // 0x3F318000: 9 significant bits, k·LN2_HI is exact
    const LN2_LO: f32 = -2.121_944_4e-4; // ln 2 − LN2_HI
    const ROUND: f32 = 12_582_912.0; // 1.5 · 2^23: adding it rounds to an integer
    let inside = x >= -87.0;
    let x = if inside { x } else { 0.0 };
    let t = x * LOG2E + ROUND;
    let k = t - ROUND;
    let r = (x - k * LN2_HI) - k * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0
                        + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    // The low bits of t hold k (two's complement, |k| ≤ 126 here).
    let ki = (t.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let scale = f32::from_bits(((ki + 127) as u32) << 23);
    if inside { p * scale } else { 0.0 }
}

/// The log-domain iteration of the facts, with max-shifted log-sum-exp, in f64 (module docs).
fn log_domain(p: &OtProblem<'_>, m: &Marginals, vectors: &mut [f64], q: &mut [f32], s: &mut [f32]) {
    let k = p.ref_valid.len();
    let n = k + 1;
    let (u, rest) = vectors.split_at_mut(n);
    let (v, rest) = rest.split_at_mut(n);
    let (log_mu, rest) = rest.split_at_mut(n);
    let (log_nu, rest) = rest.split_at_mut(n);
    let (mx, rest) = rest.split_at_mut(n);
    let acc = &mut rest[..n];
    let (nr, nc) = (m.rows as f64, m.cols as f64);
    let norm = -libm::log(nr + nc);
    let log_marginal = |mask: &[bool], i: usize, dustbin: f64| match mask.get(i) {
        None => dustbin,
        Some(true) => norm,
        Some(false) => MASKED as f64,
    };
    for i in 0..n {
        log_mu[i] = log_marginal(p.ref_valid, i, libm::log(nc) + norm);
        log_nu[i] = log_marginal(p.src_valid, i, libm::log(nr) + norm);
    }
    // Z (exact in f32) lives in `q` during the iteration.
    for (i, row) in q.chunks_exact_mut(n).enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            *x = z(p, i, j);
        }
    }
    u.fill(0.0);
    v.fill(0.0);
    for _ in 0..p.iterations {
        for (i, row) in q.chunks_exact(n).enumerate() {
            let mut top = f64::NEG_INFINITY;
            for (&zij, &vj) in row.iter().zip(v.iter()) {
                top = top.max(zij as f64 + vj);
            }
            let mut sum = 0.0f64;
            for (&zij, &vj) in row.iter().zip(v.iter()) {
                sum += libm::exp(zij as f64 + vj - top);
            }
            u[i] = log_mu[i] - (top + libm::log(sum));
        }
        mx.fill(f64::NEG_INFINITY);
        for (row, &ui) in q.chunks_exact(n).zip(u.iter()) {
            for (x, &zij) in mx.iter_mut().zip(row) {
                *x = x.max(zij as f64 + ui);
            }
        }
        acc.fill(0.0);
        for (row, &ui) in q.chunks_exact(n).zip(u.iter()) {
            for ((a, &zij), &top) in acc.iter_mut().zip(row).zip(mx.iter()) {
                *a += libm::exp(zij as f64 + ui - top);
            }
        }
        for j in 0..n {
            v[j] = log_nu[j] - (mx[j] + libm::log(acc[j]));
        }
    }
    // Q = ((Z + u) + v) − norm, and exp(Q) of the valid K × K cells from the f64 value.
    for (i, row) in q.chunks_exact_mut(n).enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            let qij = *x as f64 + u[i] + v[j] - norm;
            if i < k && j < k {
                s[i * k + j] = if p.ref_valid[i] && p.src_valid[j] {
                    libm::exp(qij) as f32
                } else {
                    0.0
                };
            }
            *x = qij as f32;
        }
    }
}

/// `out += a · x`, elementwise (vectorises: no reduction across lanes).
fn axpy(out: &mut [f32], a: f32, x: &[f32]) {
    for (o, &xi) in out.iter_mut().zip(x) {
        *o += a * xi;
    }
}

/// The exp-domain state of one problem: kernel 𝒦_ij = exp(Z_ij + U_i + V_j) (and its
/// transpose) with absorbed potentials U, V (f64), scalings a, b (f32) and the marginals scaled
/// by n_r + n_c, μ′ = (1, …, 1, n_c), ν′ = (1, …, 1, n_r). The log-domain potentials are
/// u_i = U_i + log a_i + norm, v_j = V_j + log b_j, so Q_ij = Z_ij + U_i + log a_i + V_j + log b_j
/// and exp(Q_ij) = 𝒦_ij a_i b_j.
struct ExpDomain<'p, 's> {
    p: &'p OtProblem<'p>,
    n: usize,
    kernel: &'s mut [f32],
    kernel_t: &'s mut [f32],
    pot_u: &'s mut [f64],
    pot_v: &'s mut [f64],
    a: &'s mut [f32],
    b: &'s mut [f32],
    mu: &'s mut [f32],
    nu: &'s mut [f32],
}

impl ExpDomain<'_, '_> {
    fn row_ok(&self, i: usize) -> bool {
        valid(self.p.ref_valid, i)
    }

    fn col_ok(&self, j: usize) -> bool {
        valid(self.p.src_valid, j)
    }

    fn set(&mut self, i: usize, j: usize, x: f32) {
        self.kernel[i * self.n + j] = x;
        self.kernel_t[j * self.n + i] = x;
    }

    /// Absorbs row i exactly: U_i = log μ′_i − LSE_j(Z_ij + V_j + log b_j) (the log-domain
    /// update), a_i = 1, and the row of 𝒦 recomputed from Z in f64.
    fn absorb_row(&mut self, i: usize) {
        let n = self.n;
        let arg = |s: &Self, j: usize| z(s.p, i, j) as f64 + s.pot_v[j] + libm::log(s.b[j] as f64);
        let lse = log_sum_exp((0..n).filter(|&j| self.col_ok(j)).map(|j| arg(self, j)));
        self.pot_u[i] = libm::log(self.mu[i] as f64) - lse;
        self.a[i] = 1.0;
        let p = self.p;
        for j in (0..n).filter(|&j| valid(p.src_valid, j)) {
            let x = libm::exp(z(p, i, j) as f64 + self.pot_u[i] + self.pot_v[j]) as f32;
            self.set(i, j, x);
        }
    }

    /// Absorbs column j exactly: V_j = log ν′_j − LSE_i(Z_ij + U_i + log a_i), b_j = 1, and the
    /// column of 𝒦 recomputed from Z in f64.
    fn absorb_col(&mut self, j: usize) {
        let n = self.n;
        let arg = |s: &Self, i: usize| z(s.p, i, j) as f64 + s.pot_u[i] + libm::log(s.a[i] as f64);
        let lse = log_sum_exp((0..n).filter(|&i| self.row_ok(i)).map(|i| arg(self, i)));
        self.pot_v[j] = libm::log(self.nu[j] as f64) - lse;
        self.b[j] = 1.0;
        let p = self.p;
        for i in (0..n).filter(|&i| valid(p.ref_valid, i)) {
            let x = libm::exp(z(p, i, j) as f64 + self.pot_u[i] + self.pot_v[j]) as f32;
            self.set(i, j, x);
        }
    }
}

/// Max-shifted log-sum-exp in f64 of a non-empty sequence.
fn log_sum_exp(xs: impl Iterator<Item = f64> + Clone) -> f64 {
    let top = xs.clone().fold(f64::NEG_INFINITY, f64::max);
    top + libm::log(xs.map(|x| libm::exp(x - top)).sum::<f64>())
}

/// Whether a scaling lies in the window the exp domain keeps (module docs).
fn in_window(x: f32) -> bool {
    (SCALE_MIN..=SCALE_MAX).contains(&x)
}

/// The exp-domain iteration; `None` where it cannot run (a non-finite score or α).
fn exp_domain(
    p: &OtProblem<'_>,
    m: &Marginals,
    scratch: &mut OtScratch<'_>,
    q: &mut [f32],
    s: &mut [f32],
) -> Option<u32> {
    let k = p.ref_valid.len();
    let n = k + 1;
    let finite = p.alpha.is_finite()
        && p.scores
            .chunks_exact(k)
            .zip(p.ref_valid)
            .filter(|(_, ok)| **ok)
            .all(|(row, _)| {
                row.iter()
                    .zip(p.src_valid)
                    .all(|(x, ok)| !ok || x.is_finite())
            });
    if !finite {
        return None;
    }
    let (low, high) = scratch.vectors.split_at_mut(3 * n);
    let (pot_u, rest) = high.split_at_mut(n);
    let pot_v = &mut rest[..n];
    let low: &mut [f32] = bytemuck::cast_slice_mut(low);
    let (a, rest) = low.split_at_mut(n);
    let (b, rest) = rest.split_at_mut(n);
    let (mu, rest) = rest.split_at_mut(n);
    let (nu, rest) = rest.split_at_mut(n);
    let sums = &mut rest[..n];
    let mut e = ExpDomain {
        p,
        n,
        kernel: &mut *scratch.kernel,
        kernel_t: &mut *scratch.kernel_t,
        pot_u,
        pot_v,
        a,
        b,
        mu,
        nu,
    };

    // Start: U_i = −m_i with the row maximum m_i of the valid cells, V = 0, b = 1, so
    // 𝒦_ij = exp(Z_ij − m_i) ∈ (0, 1] with a 1 in every valid row.
    for i in 0..n {
        let (r, c) = (e.row_ok(i), e.col_ok(i));
        e.mu[i] = match (r, i == k) {
            (false, _) => 0.0,
            (true, true) => m.cols as f32,
            (true, false) => 1.0,
        };
        e.nu[i] = match (c, i == k) {
            (false, _) => 0.0,
            (true, true) => m.rows as f32,
            (true, false) => 1.0,
        };
        e.a[i] = 0.0;
        e.b[i] = if c { 1.0 } else { 0.0 };
        e.pot_v[i] = 0.0;
        // Row i of Z into the kernel (−1e12 on masked cells, whose exp is 0 below).
        z_row(p, i, &mut e.kernel[i * n..(i + 1) * n]);
        let row = &mut e.kernel[i * n..(i + 1) * n];
        let top = row.iter().fold(MASKED, |t, &x| t.max(x));
        e.pot_u[i] = if r { -(top as f64) } else { 0.0 };
        for x in row.iter_mut() {
            // x − top exactly as d + err (TwoSum), and e^(d + err) ≈ e^d (1 + err).
            let d = *x - top;
            let bb = d - *x;
            let err = (*x - (d - bb)) + (-top - bb);
            *x = if r {
                exp_nonpositive(d) * (1.0 + err)
            } else {
                0.0
            };
        }
    }
    transpose(e.kernel, e.kernel_t, n);

    let mut done = 0;
    while done < p.iterations {
        done += 1;
        let mut absorbed = false;
        // a = μ′ / (𝒦 b), as Σ_j b_j 𝒦ᵀ[j, :].
        sums.fill(0.0);
        for (j, &bj) in e.b.iter().enumerate() {
            if bj != 0.0 {
                axpy(sums, bj, &e.kernel_t[j * n..(j + 1) * n]);
            }
        }
        for (i, &sum) in sums.iter().enumerate() {
            if e.row_ok(i) {
                let x = e.mu[i] / sum;
                if x.is_nan() {
                    return None;
                }
                if in_window(x) {
                    e.a[i] = x;
                } else {
                    e.absorb_row(i);
                    absorbed = true;
                }
            }
        }
        // b = ν′ / (𝒦ᵀ a), as Σ_i a_i 𝒦[i, :].
        sums.fill(0.0);
        for (i, &ai) in e.a.iter().enumerate() {
            if ai != 0.0 {
                axpy(sums, ai, &e.kernel[i * n..(i + 1) * n]);
            }
        }
        let mut changed = false;
        for (j, &sum) in sums.iter().enumerate() {
            if e.col_ok(j) {
                let x = e.nu[j] / sum;
                if x.is_nan() {
                    return None;
                }
                if in_window(x) {
                    changed |= x.to_bits() != e.b[j].to_bits();
                    e.b[j] = x;
                } else {
                    e.absorb_col(j);
                    absorbed = true;
                }
            }
        }
        if !changed && !absorbed {
            break;
        }
    }

    // exp(Q) on the K × K block, then Q = Z + (U + log a) + (V + log b) in f64 (potentials 0 on
    // invalid slots, as the log domain leaves them in f32).
    for (i, row) in s.chunks_exact_mut(k).enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            *x = e.kernel[i * n + j] * e.a[i] * e.b[j];
        }
    }
    for i in 0..n {
        e.pot_u[i] = if e.row_ok(i) {
            e.pot_u[i] + libm::log(e.a[i] as f64)
        } else {
            0.0
        };
        e.pot_v[i] = if e.col_ok(i) {
            e.pot_v[i] + libm::log(e.b[i] as f64)
        } else {
            0.0
        };
    }
    for (i, row) in q.chunks_exact_mut(n).enumerate() {
        z_row(p, i, row);
        let ui = e.pot_u[i];
        for (x, &vj) in row.iter_mut().zip(e.pot_v.iter()) {
            *x = (*x as f64 + ui + vj) as f32;
        }
    }
    Some(done)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Within 2 ulp of the correctly rounded value on [−87, 0] (sampled densely and at the
    /// reduction boundaries), 0 below, 0 for NaN.
    #[test]
    fn exp_nonpositive_is_accurate() {
        let check = |x: f32| {
            let want = libm::exp(x as f64);
            let got = exp_nonpositive(x) as f64;
            let ulp = (want as f32).to_bits();
            let ulp = f32::from_bits(ulp + 1) as f64 - f32::from_bits(ulp) as f64;
            let e = (got - want).abs() / ulp;
            assert!(e <= 2.0, "exp({x}) = {got}, want {want} ({e:.2} ulp)");
        };
        for i in 0..=870_000 {
            check(-(i as f32) * 1e-4);
        }
        for k in 0..=125 {
            let half = (k as f32 + 0.5) * core::f32::consts::LN_2;
            for x in [
                -half,
                f32::from_bits(half.to_bits() + 1),
                f32::from_bits(half.to_bits() - 1),
            ] {
                if x <= 87.0 {
                    check(-x);
                }
            }
        }
        assert_eq!(exp_nonpositive(-87.5), 0.0);
        assert_eq!(exp_nonpositive(-1e12), 0.0);
        assert_eq!(exp_nonpositive(f32::NAN), 0.0);
        assert_eq!(exp_nonpositive(0.0), 1.0);
    }
}
