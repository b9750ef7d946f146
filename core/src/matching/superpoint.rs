//! Superpoint matching with dual normalisation (facts §5.3, §8 item 28).
//!
//! On L2-normalised features `A` (ref) and `B` (src) of the kept (non-empty) nodes:
//! `S_ij = exp(−max(2 − 2·A_i·B_j, 0))`, dually normalised
//! `S̃_ij = (S_ij / Σ_j′ S_ij′) · (S_ij / Σ_i′ S_i′j)`, then the top `k = min(k_max, N′·M′)`
//! values of `S̃` flattened row-major.
//!
//! No `N′ × M′` buffer: a first pass accumulates the row and column sums (compensated, so the
//! sums are correctly rounded up to a few ulps, like torch's cascaded reduction), a second
//! pass recomputes each `S_ij` — bit for bit, it is deterministic — and streams `S̃_ij` into a
//! bounded [`TopK`]. Ties: descending score, then ascending flat index (which, the kept-node
//! maps being increasing, is ascending `(ref node, src node)` in the original numbering).

use crate::error::{CloudId, Error, Result, Shortage};
use crate::matching::topk::TopK;
use crate::nn::dot;

/// One side of a matching problem: `rows × channels` features, row-major, with a validity
/// predicate over the rows (the node mask; every row for skeleton points).
#[derive(Debug, Clone, Copy)]
pub struct Side<'a, V: Fn(usize) -> bool> {
    /// Features, L2-normalised per row.
    pub feats: &'a [f32],
    /// Row count.
    pub rows: usize,
    /// Whether row `i` takes part (non-empty node).
    pub valid: V,
}

/// Output storage of a matching: the selected pairs, best first. Its length (the shortest of
/// the three) is the most pairs kept, `k_max`.
#[derive(Debug)]
pub struct Selection<'a> {
    /// Ref row of each pair (original numbering).
    pub ref_index: &'a mut [u32],
    /// Src row of each pair (original numbering).
    pub src_index: &'a mut [u32],
    /// `S̃` (or `S` without dual normalisation) of each pair.
    pub score: &'a mut [f32],
}

/// Elements of the `sums` scratch of [`superpoint_matching`] for `n` ref and `m` src rows.
pub const fn sums_len(n: usize, m: usize) -> usize {
    crate::arena::size::prod(&[2, n.saturating_add(m)])
}

/// `S_ij` from the dot product of two unit vectors: `exp(−clamp(2 − 2·a·b, min 0))` (the clamp
/// keeps a NaN, as torch's does).
#[inline]
fn similarity(a: &[f32], b: &[f32]) -> f32 {
    let sq = 2.0 - 2.0 * dot(a, b);
    libm::expf(-(if sq < 0.0 { 0.0 } else { sq }))
}

/// Neumaier-compensated accumulation into `(sum, compensation)`.
#[inline]
fn accumulate(sum: &mut f32, comp: &mut f32, x: f32) {
    let t = *sum + x;
    if sum.abs() >= x.abs() {
        *comp += (*sum - t) + x;
    } else {
        *comp += (x - t) + *sum;
    }
    *sum = t;
}

/// Superpoint matching of `reference` against `source` (facts §5.3). `dual` selects the dual
/// normalisation (`matching.dual_normalization`); `sums` is scratch of
/// [`sums_len`]`(rows, rows)` elements. Writes the `min(k_max, N′·M′)` best pairs to `out`,
/// best first, and returns their count.
///
/// Errors: a side without a valid row → [`Error::TooFewPoints`] (`Superpoints`, `cloud` of that
/// side: every node is empty); feature lengths that are not `rows × channels`, or short
/// scratch, → [`Error::Internal`]. Features are not checked: a non-finite one makes scores NaN,
/// which rank last.
pub fn superpoint_matching<R: Fn(usize) -> bool, S: Fn(usize) -> bool>(
    reference: &Side<'_, R>,
    source: &Side<'_, S>,
    channels: usize,
    dual: bool,
    sums: &mut [f32],
    out: Selection<'_>,
) -> Result<usize> {
    let (n, m) = (reference.rows, source.rows);
    let shape_ok = |s: usize, rows: usize| rows.checked_mul(channels) == Some(s);
    if !shape_ok(reference.feats.len(), n)
        || !shape_ok(source.feats.len(), m)
        || channels == 0
        || u32::try_from(n.max(m)).is_err()
    {
        return Err(Error::Internal);
    }
    let kept_n = (0..n).filter(|&i| (reference.valid)(i)).count();
    let kept_m = (0..m).filter(|&j| (source.valid)(j)).count();
    for (kept, cloud) in [(kept_n, CloudId::Ref), (kept_m, CloudId::Src)] {
        if kept == 0 {
            return Err(Error::TooFewPoints {
                cloud,
                what: Shortage::Superpoints,
                needed: 1,
                found: 0,
            });
        }
    }
    let sums = sums.get_mut(..sums_len(n, m)).ok_or(Error::Internal)?;
    let (row_sum, rest) = sums.split_at_mut(n);
    let (col_sum, rest) = rest.split_at_mut(m);
    let (row_comp, col_comp) = rest.split_at_mut(n);
    let ref_rows = reference.feats.chunks_exact(channels).enumerate();
    let src_rows = || source.feats.chunks_exact(channels).enumerate();

    if dual {
        for s in [&mut *row_sum, &mut *col_sum, &mut *row_comp, &mut *col_comp] {
            s.fill(0.0);
        }
        for (i, a) in ref_rows.clone() {
            if !(reference.valid)(i) {
                continue;
            }
            for (j, b) in src_rows() {
                if !(source.valid)(j) {
                    continue;
                }
                let s = similarity(a, b);
                accumulate(&mut row_sum[i], &mut row_comp[i], s);
                accumulate(&mut col_sum[j], &mut col_comp[j], s);
            }
        }
        for (s, c) in row_sum.iter_mut().zip(row_comp.iter()) {
            *s += *c;
        }
        for (s, c) in col_sum.iter_mut().zip(col_comp.iter()) {
            *s += *c;
        }
    }

    let mut top = TopK::new(out.score, out.ref_index, out.src_index);
    for (i, a) in ref_rows {
        if !(reference.valid)(i) {
            continue;
        }
        for (j, b) in src_rows() {
            if !(source.valid)(j) {
                continue;
            }
            let s = similarity(a, b);
            let score = if dual {
                (s / row_sum[i]) * (s / col_sum[j])
            } else {
                s
            };
            top.push(score, i as u32, j as u32);
        }
    }
    Ok(top.finish())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(
        a: &[f32],
        b: &[f32],
        valid_a: impl Fn(usize) -> bool,
        dual: bool,
        out: (&mut [u32], &mut [u32], &mut [f32]),
    ) -> Result<usize> {
        let mut sums = [0f32; 32];
        superpoint_matching(
            &Side {
                feats: a,
                rows: a.len() / 2,
                valid: valid_a,
            },
            &Side {
                feats: b,
                rows: b.len() / 2,
                valid: |_| true,
            },
            2,
            dual,
            &mut sums,
            Selection {
                ref_index: out.0,
                src_index: out.1,
                score: out.2,
            },
        )
    }

    #[test]
    fn equal_scores_go_by_flat_index_in_the_original_numbering() {
        // Ref rows 1 and 2 are equal; row 0 is masked out.
        let a = [0.6, 0.8, 1.0, 0.0, 1.0, 0.0, 0.0, 1.0];
        let b = [1.0, 0.0, 0.0, 1.0];
        let (mut r, mut s, mut c) = ([0u32; 5], [0u32; 5], [0f32; 5]);
        let n = run(&a, &b, |i| i != 0, false, (&mut r, &mut s, &mut c)).unwrap();
        assert_eq!(n, 5);
        assert_eq!(r, [1, 2, 3, 1, 2]);
        assert_eq!(s, [0, 0, 1, 1, 1]);
        let far = libm::expf(-2.0);
        assert_eq!(c, [1.0, 1.0, 1.0, far, far]);
        // Only N′·M′ = 6 pairs exist.
        let (mut r, mut s, mut c) = ([9u32; 8], [9u32; 8], [0f32; 8]);
        assert_eq!(
            run(&a, &b, |i| i != 0, false, (&mut r, &mut s, &mut c)),
            Ok(6)
        );
        assert_eq!((r[5], s[5], r[6]), (3, 0, 9));
    }

    #[test]
    fn dual_normalisation_divides_by_row_and_column_sums() {
        let a = [1.0, 0.0, 0.0, 1.0];
        let b = [1.0, 0.0, 0.6, 0.8, 0.0, 1.0];
        let (mut r, mut s, mut c) = ([0u32; 6], [0u32; 6], [0f32; 6]);
        assert_eq!(run(&a, &b, |_| true, true, (&mut r, &mut s, &mut c)), Ok(6));
        let sim = |x: [f32; 2], y: [f32; 2]| {
            (-(2.0 - 2.0 * (x[0] as f64 * y[0] as f64 + x[1] as f64 * y[1] as f64))).exp()
        };
        let (ra, rb) = (
            [[1.0, 0.0], [0.0, 1.0]],
            [[1.0, 0.0], [0.6, 0.8], [0.0, 1.0]],
        );
        for p in 0..6 {
            let (i, j) = (r[p] as usize, s[p] as usize);
            let row: f64 = rb.iter().map(|&y| sim(ra[i], y)).sum();
            let col: f64 = ra.iter().map(|&x| sim(x, rb[j])).sum();
            let v = sim(ra[i], rb[j]);
            let want = (v / row) * (v / col);
            assert!(
                (c[p] as f64 - want).abs() <= 1e-6 * want,
                "{p}: {} vs {want}",
                c[p]
            );
        }
        for w in c.windows(2) {
            assert!(w[0] >= w[1]);
        }
    }

    #[test]
    fn a_side_without_valid_rows_is_refused() {
        let a = [1.0, 0.0];
        let (mut r, mut s, mut c) = ([0u32; 2], [0u32; 2], [0f32; 2]);
        assert_eq!(
            run(&a, &a, |_| false, true, (&mut r, &mut s, &mut c)),
            Err(Error::TooFewPoints {
                cloud: CloudId::Ref,
                what: Shortage::Superpoints,
                needed: 1,
                found: 0
            })
        );
        assert_eq!(
            run(&a[..1], &a, |_| true, true, (&mut r, &mut s, &mut c)),
            Err(Error::Internal)
        );
    }
}
