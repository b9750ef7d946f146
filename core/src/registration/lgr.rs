//! Local-to-global registration (facts §5.5, §8 items 31–36), streaming the patch pairs.
//!
//! Pass 1, one patch pair p at a time: gather the two patches' fine features, C_p, the
//! optimal transport (only this pair's (K+1)² matrices exist at any time), S = exp(Q′) without
//! dustbins, the mutual top-k selection, and the pair's correspondences appended to the dense
//! list in row-major (i, j) order. Pass 2: one weighted-Kabsch hypothesis per chunk (the
//! correspondences of one pair) with at least `correspondence_threshold` entries, each scored
//! by its unweighted inlier count over all correspondences; the first maximum wins. Pass 3:
//! refinement on the inlier-masked original scores.
//!
//! Top-k tie rule: among equal scores the lower slot index ranks first (the original leaves the
//! order of exact ties to `torch.topk`; with float scores they arise only between zeros of
//! masked cells, which never pass the threshold).

use crate::arena::{Capacity, Carver};
use crate::config::ModelConfig;
use crate::error::{CloudId, Error, Resource, Result};
use crate::input::Point;
use crate::matching::topk::TopK as Best;
use crate::registration::kabsch::{Transform, inlier_bound, squared_residual, weighted_kabsch};
use crate::registration::optimal_transport::{
    OtPath, OtProblem, OtScratch, SinkhornMode, optimal_transport, patch_scores,
};
use crate::registration::plan;

/// The fine (level-1) points of one cloud with their features.
#[derive(Debug, Clone, Copy)]
pub struct FineCloud<'a> {
    /// Fine points (N_f).
    pub points: &'a [Point],
    /// Raw (unnormalised) fine features, N_f × c row-major, c = `backbone.output_dim`.
    pub feats: &'a [f32],
}

/// The P selected patch pairs (facts §5.4): K slots per patch, each the index of a fine point
/// of that cloud, or N_f of that cloud for a padding slot.
#[derive(Debug, Clone, Copy)]
pub struct PatchPairs<'a> {
    /// Ref patches, P × K row-major.
    pub ref_patches: &'a [u32],
    /// Src patches, P × K row-major.
    pub src_patches: &'a [u32],
}

/// Intermediate results handed to the observer of [`register`], in pipeline order.
#[derive(Debug, Clone, Copy)]
pub enum Observed<'a> {
    /// C_p of pair `pair` (K × K), the original's `ot_input_scores[pair]`.
    Scores {
        /// Pair index p.
        pair: usize,
        /// K × K row-major.
        scores: &'a [f32],
    },
    /// The log-assignment Q of pair `pair` ((K+1)², dustbins last), the original's
    /// `matching_scores[pair]`.
    Transport {
        /// Pair index p.
        pair: usize,
        /// (K+1) × (K+1) row-major.
        log_assignment: &'a [f32],
        /// How it was computed.
        path: OtPath,
    },
    /// The correspondence mask of pair `pair` (K × K, 1 = correspondence), the original's
    /// `lgr_corr_mat[pair]`.
    Correspondences {
        /// Pair index p.
        pair: usize,
        /// K × K row-major, 0 or 1.
        mask: &'a [u8],
    },
    /// The hypothesis of the `index`-th kept chunk, the original's
    /// `lgr_local_transforms[index]`.
    LocalTransform {
        /// Position among the kept chunks.
        index: usize,
        /// The chunk's weighted Kabsch estimate.
        transform: &'a Transform,
        /// Its unweighted inlier count over all correspondences.
        inliers: u32,
    },
    /// The `step`-th refinement estimate (0-based), the original's
    /// `lgr_refine_transforms[step]`.
    Refinement {
        /// Refinement solve index.
        step: usize,
        /// The estimate.
        transform: &'a Transform,
    },
}

/// Result of [`register`]; the slices live in the workspace.
#[derive(Debug, Clone, Copy)]
pub struct Registration<'w> {
    /// The estimated transform mapping src into ref (`estimated_transform`).
    pub transform: Transform,
    /// Ref point of every dense correspondence (`ref_corr_points`).
    pub ref_points: &'w [Point],
    /// Src point of every dense correspondence (`src_corr_points`).
    pub src_points: &'w [Point],
    /// Score exp(Q′) of every dense correspondence (`corr_scores`).
    pub scores: &'w [f32],
    /// Local hypotheses evaluated (kept chunks); 0 means the degenerate branch was taken.
    pub hypotheses: u32,
    /// Inliers (over all correspondences) of the winning hypothesis, or, in the degenerate
    /// branch, of the all-correspondence estimate that seeds the refinement.
    pub inliers: u32,
}

/// Runs optimal transport and local-to-global registration on the P patch pairs (facts
/// §5.4–5.6), taking the regions of [`plan::region`] from `carver`.
///
/// With `registration.correspondence_limit = n ≠ 0` and more than `n` dense correspondences,
/// the hypotheses are still estimated on the chunks of all of them, but inliers are counted,
/// and the refinement runs, on the verification set: the `n` best by score (descending; ties
/// by ascending enumeration index, where the official `topk` leaves the order open). The
/// returned correspondences are all of them either way (facts §5.5).
///
/// Errors: an invalid configuration is [`Error::InvalidConfig`]; a non-finite α is
/// [`Error::InvalidConfig`] naming `optimal_transport.alpha`; a non-finite fine point is
/// [`Error::NonFiniteCoordinate`], a non-finite fine feature [`Error::NonFiniteFeature`]; more
/// dense correspondences than
/// [`Capacity::correspondences`] is [`Error::CapacityExceeded`] with resource
/// [`Resource::Correspondences`] and the exact count needed (nothing is truncated); malformed
/// stage inputs (feature rows not N_f × c, patch tables of different lengths or not a multiple
/// of K, a slot index above N_f) are [`Error::Internal`], as they can only come from an
/// engine bug upstream.
#[allow(clippy::too_many_arguments)]
pub fn register<'w>(
    config: &ModelConfig,
    cap: &Capacity,
    alpha: f32,
    mode: SinkhornMode,
    clouds: [FineCloud<'_>; 2],
    pairs: PatchPairs<'_>,
    carver: &mut Carver<'w>,
    mut observe: impl FnMut(Observed<'_>),
) -> Result<Registration<'w>> {
    config.validate()?;
    let r = &config.registration;
    if !alpha.is_finite() {
        return Err(Error::InvalidConfig {
            field: "optimal_transport.alpha",
        });
    }
    let k = plan::patch_slots(config);
    let c = config.backbone.output_dim as usize;
    for (id, cloud) in [CloudId::Ref, CloudId::Src].into_iter().zip(&clouds) {
        check_cloud(id, cloud, c)?;
    }
    let entries = pairs.ref_patches.len();
    if pairs.src_patches.len() != entries || !entries.is_multiple_of(k) {
        return Err(Error::Internal);
    }

    let elems = |i: usize, size: usize| -> Result<usize> {
        plan::region(config, cap, i)
            .map(|reg| reg.bytes / size)
            .ok_or(Error::Internal)
    };
    let ref_feats = carver.take::<f32>(elems(0, 4)?)?;
    let src_feats = carver.take::<f32>(elems(1, 4)?)?;
    let scores = carver.take::<f32>(elems(2, 4)?)?;
    let q = carver.take::<f32>(elems(3, 4)?)?;
    let kernel = carver.take::<f32>(elems(4, 4)?)?;
    let kernel_t = carver.take::<f32>(elems(5, 4)?)?;
    let vectors = carver.take::<f64>(elems(6, 8)?)?;
    let masks = carver.take::<u8>(elems(7, 1)?)?;
    let assignment = carver.take::<f32>(elems(8, 4)?)?;
    let selection = carver.take::<u8>(elems(9, 1)?)?;
    let mut top = TopK {
        scores: carver.take::<f32>(elems(10, 4)?)?,
        slots: carver.take::<u32>(elems(11, 4)?)?,
    };
    let corr_ref = carver.take::<Point>(elems(12, size_of::<Point>())?)?;
    let corr_src = carver.take::<Point>(elems(13, size_of::<Point>())?)?;
    let corr_scores = carver.take::<f32>(elems(14, 4)?)?;
    let weights = carver.take::<f32>(elems(15, 4)?)?;
    let starts = carver.take::<u32>(elems(16, 4)?)?;
    let verify_scores = carver.take::<f32>(elems(17, 4)?)?;
    let verify_index = carver.take::<u32>(elems(18, 4)?)?;
    let verify_aux = carver.take::<u32>(elems(19, 4)?)?;
    let verify_ref = carver.take::<Point>(elems(20, size_of::<Point>())?)?;
    let verify_src = carver.take::<Point>(elems(21, size_of::<Point>())?)?;
    let pack = carver.take::<f32>(elems(22, 4)?)?;
    let capacity = corr_scores.len();

    let masks: &mut [bool] =
        bytemuck::checked::try_cast_slice_mut(masks).map_err(|_| Error::Internal)?;
    let (ref_valid, src_valid) = masks.split_at_mut(k);
    let mut scratch = OtScratch {
        kernel,
        kernel_t,
        vectors,
    };

    // Pass 1: patch pairs, one at a time.
    let mut count = 0usize;
    for (p, (rp, sp)) in pairs
        .ref_patches
        .chunks_exact(k)
        .zip(pairs.src_patches.chunks_exact(k))
        .enumerate()
    {
        gather(&clouds[0], rp, c, ref_feats, ref_valid)?;
        gather(&clouds[1], sp, c, src_feats, src_valid)?;
        patch_scores(ref_feats, src_feats, k, c, scores, pack)?;
        observe(Observed::Scores { pair: p, scores });
        let problem = OtProblem {
            scores,
            ref_valid,
            src_valid,
            alpha,
            iterations: config.matching.num_sinkhorn_iterations as u32,
        };
        let path = optimal_transport(mode, &problem, &mut scratch, q, assignment)?;
        observe(Observed::Transport {
            pair: p,
            log_assignment: q,
            path,
        });
        select(
            config, assignment, ref_valid, src_valid, &mut top, selection,
        );
        observe(Observed::Correspondences {
            pair: p,
            mask: selection,
        });
        let first = count;
        for (cell, _) in selection.iter().enumerate().filter(|(_, m)| **m != 0) {
            if count < capacity {
                let (i, j) = (cell / k, cell % k);
                let point = |cloud: &FineCloud<'_>, slot: u32| {
                    cloud
                        .points
                        .get(slot as usize)
                        .copied()
                        .ok_or(Error::Internal)
                };
                corr_ref[count] = point(&clouds[0], rp[i])?;
                corr_src[count] = point(&clouds[1], sp[j])?;
                corr_scores[count] = assignment[cell];
                if count == first {
                    starts[count / 32] |= 1 << (count % 32);
                }
            }
            count += 1;
        }
    }
    if count > capacity {
        return Err(Error::CapacityExceeded {
            what: Resource::Correspondences,
            needed: count as u64,
            capacity: capacity as u64,
        });
    }
    let corr_ref: &'w [Point] = &corr_ref[..count];
    let corr_src: &'w [Point] = &corr_src[..count];
    let corr_scores: &'w [f32] = &corr_scores[..count];
    let bound = inlier_bound(r.acceptance_radius);

    // The verification set: all correspondences, or the best `correspondence_limit`.
    let limit = r.correspondence_limit as usize;
    let (v_ref, v_src, v_scores): (&[Point], &[Point], &[f32]) = if limit != 0 && count > limit {
        let mut best = Best::new(&mut *verify_scores, &mut *verify_index, &mut *verify_aux);
        for (i, &s) in corr_scores.iter().enumerate() {
            best.push(s, i as u32, 0);
        }
        let n = best.finish();
        if n != limit || verify_ref.len() < n || verify_src.len() < n {
            return Err(Error::Internal);
        }
        for (v, &i) in verify_index[..n].iter().enumerate() {
            verify_ref[v] = corr_ref[i as usize];
            verify_src[v] = corr_src[i as usize];
        }
        (&verify_ref[..n], &verify_src[..n], &verify_scores[..n])
    } else {
        (corr_ref, corr_src, corr_scores)
    };
    let weights = &mut weights[..v_scores.len()];

    // Pass 2: one hypothesis per chunk with enough correspondences.
    let threshold = r.correspondence_threshold as usize;
    let mut hypotheses = 0u32;
    let mut best: Option<(Transform, u32)> = None;
    let mut start = 0;
    while start < count {
        let mut end = start + 1;
        while end < count && starts[end / 32] & (1 << (end % 32)) == 0 {
            end += 1;
        }
        if end - start >= threshold {
            let t = weighted_kabsch(
                &corr_ref[start..end],
                &corr_src[start..end],
                &corr_scores[start..end],
            );
            let inliers = count_inliers(&t, v_ref, v_src, bound);
            observe(Observed::LocalTransform {
                index: hypotheses as usize,
                transform: &t,
                inliers,
            });
            if best.is_none_or(|(_, n)| inliers > n) {
                best = Some((t, inliers));
            }
            hypotheses += 1;
        }
        start = end;
    }
    let (seed, inliers) = match best {
        Some(b) => b,
        // Degenerate branch: seed with all correspondences.
        None => {
            let t = weighted_kabsch(v_ref, v_src, v_scores);
            (t, count_inliers(&t, v_ref, v_src, bound))
        }
    };

    // Pass 3: refinement, always re-masking the original scores.
    let mut transform = seed;
    let solves = 1 + (r.num_refinement_steps as usize).saturating_sub(1);
    for step in 0..solves {
        mask_scores(&transform, v_ref, v_src, v_scores, bound, weights);
        transform = weighted_kabsch(v_ref, v_src, weights);
        observe(Observed::Refinement {
            step,
            transform: &transform,
        });
    }
    Ok(Registration {
        transform,
        ref_points: corr_ref,
        src_points: corr_src,
        scores: corr_scores,
        hypotheses,
        inliers,
    })
}

fn check_cloud(id: CloudId, cloud: &FineCloud<'_>, c: usize) -> Result<()> {
    let n = cloud.points.len();
    if n >= u32::MAX as usize || Some(cloud.feats.len()) != n.checked_mul(c) {
        return Err(Error::Internal);
    }
    if let Some(index) = cloud
        .points
        .iter()
        .position(|p| !p.iter().all(|v| v.is_finite()))
    {
        return Err(Error::NonFiniteCoordinate {
            cloud: id,
            index: index as u32,
        });
    }
    if !cloud.feats.iter().all(|v| v.is_finite()) {
        return Err(Error::NonFiniteFeature { cloud: id });
    }
    Ok(())
}

/// Gathers the features of one patch (zero rows for padding slots) and its slot validity.
fn gather(
    cloud: &FineCloud<'_>,
    slots: &[u32],
    c: usize,
    feats: &mut [f32],
    valid: &mut [bool],
) -> Result<()> {
    let n = cloud.points.len();
    for ((&slot, row), ok) in slots.iter().zip(feats.chunks_exact_mut(c)).zip(valid) {
        let slot = slot as usize;
        *ok = slot < n;
        match slot.cmp(&n) {
            core::cmp::Ordering::Less => row.copy_from_slice(&cloud.feats[slot * c..][..c]),
            core::cmp::Ordering::Equal => row.fill(0.0),
            core::cmp::Ordering::Greater => return Err(Error::Internal),
        }
    }
    Ok(())
}

const ROW: u8 = 1;
const COL: u8 = 2;

/// Scratch of the top-k selection: for each of up to K lines its best k scores and their
/// positions, best first (K · k entries each).
struct TopK<'a> {
    scores: &'a mut [f32],
    slots: &'a mut [u32],
}

/// Offers `x` at position `t` to one line's sorted best-k list (`scores`, `slots`, k entries,
/// empty slots at −∞). A later cell displaces an earlier one only when strictly greater, so
/// ties go to the lower index.
fn offer(scores: &mut [f32], slots: &mut [u32], x: f32, t: u32) {
    let k = scores.len();
    if k == 0 || x.is_nan() || x <= scores[k - 1] {
        return;
    }
    let mut p = k - 1;
    while p > 0 && x > scores[p - 1] {
        scores[p] = scores[p - 1];
        slots[p] = slots[p - 1];
        p -= 1;
    }
    scores[p] = x;
    slots[p] = t;
}

/// The correspondence mask of one pair (facts §5.5 steps 2–3): row top-k and column top-k of
/// S, each above the confidence threshold (strict), combined with AND (mutual) or OR, and
/// restricted to valid pairs. Writes 0/1 into `sel` (K × K). Both sides traverse S row by row;
/// S ≥ 0, so the −∞ of an empty list entry never competes with a cell.
fn select(
    config: &ModelConfig,
    s: &[f32],
    ref_valid: &[bool],
    src_valid: &[bool],
    top: &mut TopK<'_>,
    sel: &mut [u8],
) {
    let r = &config.registration;
    let k = ref_valid.len();
    let kk = top.scores.len() / k.max(1);
    if kk == 0 {
        sel.fill(0);
        return;
    }
    let thr = r.confidence_threshold;
    let (scores, slots) = (&mut top.scores[..k * kk], &mut top.slots[..k * kk]);
    sel.fill(0);
    // Rows: one list at a time.
    for (row, marks) in s.chunks_exact(k).zip(sel.chunks_exact_mut(k)) {
        let (ls, lt) = (&mut scores[..kk], &mut slots[..kk]);
        ls.fill(f32::NEG_INFINITY);
        for (j, &x) in row.iter().enumerate() {
            if x > ls[kk - 1] {
                offer(ls, lt, x, j as u32);
            }
        }
        for (&x, &j) in ls.iter().zip(lt.iter()) {
            if x > thr {
                marks[j as usize] |= ROW;
            }
        }
    }
    // Columns: all K lists at once, fed row by row.
    scores.fill(f32::NEG_INFINITY);
    for (i, row) in s.chunks_exact(k).enumerate() {
        for (j, &x) in row.iter().enumerate() {
            if x > scores[j * kk + kk - 1] {
                let list = j * kk..(j + 1) * kk;
                offer(&mut scores[list.clone()], &mut slots[list], x, i as u32);
            }
        }
    }
    for j in 0..k {
        for q in j * kk..(j + 1) * kk {
            if scores[q] > thr {
                sel[slots[q] as usize * k + j] |= COL;
            }
        }
    }
    for (i, row) in sel.chunks_exact_mut(k).enumerate() {
        for (x, &col_ok) in row.iter_mut().zip(src_valid) {
            let hit = if r.mutual { *x == ROW | COL } else { *x != 0 };
            *x = (hit && ref_valid[i] && col_ok) as u8;
        }
    }
}

/// Unweighted inlier count of `t` over all correspondences (`bound` from [`inlier_bound`]).
fn count_inliers(t: &Transform, ref_points: &[Point], src_points: &[Point], bound: f32) -> u32 {
    ref_points
        .iter()
        .zip(src_points)
        .filter(|(x, y)| squared_residual(t, x, y) < bound)
        .count() as u32
}

/// `out = w ⊙ [‖x − T(y)‖ < radius]` (`bound` from [`inlier_bound`]).
fn mask_scores(
    t: &Transform,
    ref_points: &[Point],
    src_points: &[Point],
    scores: &[f32],
    bound: f32,
    out: &mut [f32],
) {
    for (((o, x), y), &w) in out.iter_mut().zip(ref_points).zip(src_points).zip(scores) {
        *o = if squared_residual(t, x, y) < bound {
            w
        } else {
            0.0
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MAX: usize = 9;

    /// Whether position `t` of a line (`at(u)`, u < len) ranks among its first `k`: fewer than `k`
    /// cells are greater, or equal at a lower index.
    fn in_top_k(at: impl Fn(usize) -> f32, len: usize, t: usize, k: usize) -> bool {
        let ahead = (0..len)
            .filter(|&u| at(u) > at(t) || (at(u) == at(t) && u < t))
            .count();
        ahead < k
    }

    /// The one-pass selection agrees with the definition of the tie rule on matrices full of
    /// ties, for every k, mutual or not, with masks.
    #[test]
    fn selection_follows_the_tie_rule() {
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        for case in 0..300 {
            let k = 1 + case % MAX;
            let topk = 1 + (next() as usize) % k;
            let mut config = ModelConfig::geotransformer_3dmatch();
            config.matching.num_points_in_patch = k as u16;
            config.registration.topk = topk as u8;
            config.registration.mutual = case % 3 != 0;
            config.registration.confidence_threshold = 0.25;
            let mut s = [0f32; MAX * MAX];
            for x in &mut s[..k * k] {
                *x = (next() % 5) as f32 * 0.125;
            }
            let (mut ref_valid, mut src_valid) = ([false; MAX], [false; MAX]);
            for v in ref_valid[..k].iter_mut().chain(src_valid[..k].iter_mut()) {
                *v = next() % 4 != 0;
            }
            let (mut scores, mut slots) = ([0f32; MAX * MAX], [0u32; MAX * MAX]);
            let mut sel = [9u8; MAX * MAX];
            let mut top = TopK {
                scores: &mut scores[..k * topk],
                slots: &mut slots[..k * topk],
            };
            let (s, sel) = (&s[..k * k], &mut sel[..k * k]);
            select(&config, s, &ref_valid[..k], &src_valid[..k], &mut top, sel);
            for i in 0..k {
                for j in 0..k {
                    let x = s[i * k + j];
                    let r = in_top_k(|u| s[i * k + u], k, j, topk) && x > 0.25;
                    let c = in_top_k(|u| s[u * k + j], k, i, topk) && x > 0.25;
                    let hit = if config.registration.mutual {
                        r && c
                    } else {
                        r || c
                    };
                    let want = hit && ref_valid[i] && src_valid[j];
                    assert_eq!(sel[i * k + j] == 1, want, "case {case}, cell ({i}, {j})");
                }
            }
        }
    }
}
