//! The skeleton terms of self-attention in the tabulated mode (spec §3.2–3.3, §3.6) without
//! per-pair embedding rows.
//!
//! `r^s_ij = A·PE(Δρ_ij) + b + mean_x T^s_a(θ^s_ijx)` enters a self layer twice: as the score
//! term `q_hi·(W_s r^s_ij)_h` and in `E′_i[h] = Σ_j a_hij r^s_ij[h]`. Both are linear in
//! `r^s`, which allows:
//!
//! * **Distance difference, exactly.** With `a = ρ_i/σ^s_d`, `b = ρ_j/σ^s_d`, every frequency
//!   pair of `PE(a − b)` is `M(a)·PE(b)`, `M(a) = [[−cos ωa, sin ωa], [sin ωa, cos ωa]]`
//!   (symmetric). So the score term is `z_hi·PE(ρ_j)` with `z_hi = M(a_i)·(W_s,h A)ᵀ q_hi`,
//!   and the `E′` term is `A_h·M(a_i)·Σ_j a_hij PE(ρ_j) + b_h`: matrix products of a block of
//!   queries with the `L × d` matrix of `PE(ρ_j)` rows ([`rotate`]).
//! * **Angles, from the table.** For query `i` and head `h`, `f_hi(t) = us_hi·T^s_a[t]` over the
//!   table's grid is a matrix product too (`us_hi = W_s,hᵀ q_hi`); linear interpolation of `f_hi`
//!   equals `us_hi` dotted with the interpolated row ([`add_angle_scores`]). For `E′`, the
//!   interpolation weights of every key, times `a_hij / k_s`, accumulate on the grid
//!   ([`angle_histogram`]), and the histogram times the table gives `Σ_j a_hij mean_x
//!   T^s_a(θ^s_ijx)` — the same interpolation, summed in another order.
//!
//! Per key pair this leaves `k_s` cell lookups of `H` scalars and `k_s` histogram updates,
//! instead of `(1 + k_s)` interpolated rows of `d` channels.

use crate::transformer::embedding::Scales;
use crate::transformer::tables::Cells;

/// `z ← M(a)·z` for every frequency pair, with `pe = PE(a)` (interleaved sin, cos).
#[inline(always)]
pub(crate) fn rotate(pe: &[f32], z: &mut [f32]) {
    for (zp, p) in z.chunks_exact_mut(2).zip(pe.chunks_exact(2)) {
        let (s, c) = (p[0], p[1]);
        let (zs, zc) = (zp[0], zp[1]);
        zp[0] = s * zc - c * zs;
        zp[1] = s * zs + c * zc;
    }
}

/// `scores[j·H + h] += (1/k_s) Σ_x lerp(f_h, θ^s_jx)` for every key `j`, where `f` holds the
/// query's scalar tables (`entries × H`, head fastest) and `cells` the row's grid cells (the
/// skeleton angles are the columns after the distance and the `k` angles).
#[inline(always)]
pub(crate) fn add_angle_scores(
    f: &[f32],
    sc: &Scales,
    cells: &Cells<'_>,
    heads: usize,
    scores: &mut [f32],
) {
    match heads {
        1 => angle_scores_heads::<1>(f, sc, cells, scores),
        2 => angle_scores_heads::<2>(f, sc, cells, scores),
        4 => angle_scores_heads::<4>(f, sc, cells, scores),
        8 => angle_scores_heads::<8>(f, sc, cells, scores),
        h => angle_scores_body(f, sc, cells, h, scores),
    }
}

/// [`add_angle_scores`] for a fixed head count: each key's `k_s` lookups are summed in
/// registers before they join the scores.
#[inline(always)]
fn angle_scores_heads<const H: usize>(
    f: &[f32],
    sc: &Scales,
    cells: &Cells<'_>,
    scores: &mut [f32],
) {
    let base = 1 + sc.k;
    let inv = 1.0 / sc.ks as f32;
    for (j, out) in scores.chunks_exact_mut(H).enumerate().take(cells.len()) {
        let mut acc = [0.0f32; H];
        for x in 0..sc.ks {
            let (k, fr) = cells.at(base + x, j);
            let c = &f[k * H..(k + 2) * H];
            let (lo, hi) = c.split_at(H);
            for h in 0..H {
                acc[h] += lo[h] + fr * (hi[h] - lo[h]);
            }
        }
        for (o, a) in out.iter_mut().zip(acc) {
            *o += inv * a;
        }
    }
}

#[inline(always)]
fn angle_scores_body(f: &[f32], sc: &Scales, cells: &Cells<'_>, heads: usize, scores: &mut [f32]) {
    let base = 1 + sc.k;
    let inv = 1.0 / sc.ks as f32;
    for (j, out) in scores.chunks_exact_mut(heads).enumerate().take(cells.len()) {
        for x in 0..sc.ks {
            let (k, fr) = cells.at(base + x, j);
            let (lo, hi) = f[k * heads..(k + 2) * heads].split_at(heads);
            for ((o, &lo), &hi) in out.iter_mut().zip(lo).zip(hi) {
                *o += inv * (lo + fr * (hi - lo));
            }
        }
    }
}

/// `hist[t·H + h] = Σ_j (a_hj / k_s) Σ_x w_t(θ^s_jx)`, `w_t` the linear interpolation weight
/// of grid entry `t`; `probs` is head-major (`H × l`, `l` the keys of `cells`).
#[inline(always)]
pub(crate) fn angle_histogram(
    sc: &Scales,
    cells: &Cells<'_>,
    probs: &[f32],
    heads: usize,
    hist: &mut [f32],
) {
    match heads {
        1 => histogram_body(sc, cells, probs, 1, hist),
        2 => histogram_body(sc, cells, probs, 2, hist),
        4 => histogram_body(sc, cells, probs, 4, hist),
        8 => histogram_body(sc, cells, probs, 8, hist),
        h => histogram_body(sc, cells, probs, h, hist),
    }
}

#[inline(always)]
fn histogram_body(sc: &Scales, cells: &Cells<'_>, probs: &[f32], heads: usize, hist: &mut [f32]) {
    let base = 1 + sc.k;
    let l = cells.len();
    let inv = 1.0 / sc.ks as f32;
    hist.fill(0.0);
    let mut p = [0.0f32; 8];
    for j in 0..l {
        for (h, p) in p.iter_mut().enumerate().take(heads.min(8)) {
            *p = probs[h * l + j] * inv;
        }
        for x in 0..sc.ks {
            let (k, fr) = cells.at(base + x, j);
            let (lo, hi) = hist[k * heads..(k + 2) * heads].split_at_mut(heads);
            for (h, (lo, hi)) in lo.iter_mut().zip(hi.iter_mut()).enumerate() {
                let p = if h < 8 { p[h] } else { probs[h * l + j] * inv };
                let w = p * fr;
                *lo += p - w;
                *hi += w;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::transformer::geometry::positional_encoding;

    #[test]
    fn rotation_gives_the_encoding_of_the_difference() {
        let div: [f32; 4] = [1.0, 0.3, 0.05, 0.001];
        let (a, b) = (2.7f32, -1.3f32);
        let (mut pa, mut pb, mut pd) = ([0f32; 8], [0f32; 8], [0f32; 8]);
        positional_encoding(a, &div, &mut pa);
        positional_encoding(b, &div, &mut pb);
        positional_encoding(a - b, &div, &mut pd);
        // u·PE(a − b) = (M(a)u)·PE(b) for any u.
        let u = [0.4f32, -1.1, 0.7, 0.2, -0.5, 0.9, 1.3, -0.8];
        let want: f32 = u.iter().zip(&pd).map(|(x, y)| x * y).sum();
        let mut z = u;
        rotate(&pa, &mut z);
        let got: f32 = z.iter().zip(&pb).map(|(x, y)| x * y).sum();
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        // Σ_j w_j PE(a − b_j) = M(a) Σ_j w_j PE(b_j).
        let mut y = pb;
        rotate(&pa, &mut y);
        for (g, w) in y.iter().zip(&pd) {
            assert!((g - w).abs() < 1e-5, "{g} vs {w}");
        }
    }
}
