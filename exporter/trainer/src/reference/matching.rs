//! Matching: point-to-node partition (facts §5.2), superpoint matching with dual
//! normalisation (facts §5.3) and the Correspondence Dual-Sampler (spec §4), in burn.
//!
//! Tie and edge rules are the engine's (`speal_core::matching`): top-k by descending score,
//! exact ties by ascending flat index; patches nearest first, ties by point index; spectral
//! acceptance ties to the smaller position (the better skeletal score); `M_aa = 0`,
//! `M_ab = max(0, 1 − ((d_ref − d_src)/τ)²)`; power iteration from `1/√n`. Expanded squared
//! distances come from [`speal_core::transformer::geometry`] so that both rank the same keys.

use burn::tensor::{Device, Int, Tensor};
use speal_core::ModelConfig;
use speal_core::input::Point;
use speal_core::transformer::geometry::{expanded_sq_distance, sq_norms};

use super::embedding::points_tensor;
use super::select::{
    first_argmin, largest, read_f32, read_i64, smallest_per_row, tensor_f32, tensor_int,
};
use super::{ReferenceError, Result};

/// Spectral-denoising tolerance on `‖Δx‖∞` (spec §4).
pub const POWER_TOLERANCE: f32 = 1e-6;
/// Most power-iteration steps (spec §4).
pub const POWER_ITERATIONS: usize = 100;

/// Point-to-node partition of one cloud (facts §5.2); indices local to the cloud.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Partition {
    /// Nearest node of every fine point (first on exact ties).
    pub point_to_node: Vec<u32>,
    /// Fine points per node; a node is non-empty when `> 0`.
    pub node_sizes: Vec<u32>,
    /// `M × K` patches: each node's own points nearest first, padded with `N_f`.
    pub knn: Vec<u32>,
    /// Patch size `K`.
    pub k: usize,
}

impl Partition {
    /// Whether node `m` has a point.
    pub fn node_mask(&self, m: usize) -> bool {
        self.node_sizes.get(m).is_some_and(|&s| s > 0)
    }
}

/// A top-k selection of a matching problem (facts §5.3), best first.
#[derive(Debug, Clone, PartialEq)]
pub struct Selection {
    /// Ref row of each pair (original numbering).
    pub ref_index: Vec<u32>,
    /// Src row of each pair.
    pub src_index: Vec<u32>,
    /// Score of each pair (`S̃`, or `S` without dual normalisation).
    pub score: Vec<f32>,
    /// Kept ref rows (non-empty nodes), increasing.
    pub kept_ref: Vec<u32>,
    /// Kept src rows.
    pub kept_src: Vec<u32>,
    /// Scores of every kept pair, `kept_ref × kept_src` row-major (for margins).
    pub matrix: Vec<f32>,
}

/// Spectral denoising of the skeletal set (spec §4).
#[derive(Debug, Clone, PartialEq)]
pub struct Spectral {
    /// Compatibility `M` (`n × n`, positions in the skeletal set).
    pub compatibility: Vec<f32>,
    /// The principal eigenvector estimate `x`.
    pub eigenvector: Vec<f32>,
    /// Power-iteration steps computed.
    pub iterations: usize,
    /// `C′_s`: accepted positions in acceptance order.
    pub accepted: Vec<u32>,
}

/// Kind of a hybrid coarse correspondence (spec §4).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// Superpoint pair (node indices, node patches).
    Superpoint,
    /// Skeletal pair (skeleton indices, nearest-fine-point patches).
    Skeleton,
}

/// The hybrid coarse set `C′` with its patches (spec §4).
#[derive(Debug, Clone, PartialEq)]
pub struct Hybrid {
    /// Ref index of each entry.
    pub ref_index: Vec<u32>,
    /// Src index of each entry.
    pub src_index: Vec<u32>,
    /// Score of each entry (of its own matching problem).
    pub score: Vec<f32>,
    /// Leading superpoint entries; the rest are skeleton entries.
    pub num_superpoint: usize,
    /// Ref patches `P × K` (fine indices of ref, padding `N_f` of ref).
    pub ref_patches: Vec<u32>,
    /// Src patches `P × K`.
    pub src_patches: Vec<u32>,
    /// Patch size `K`.
    pub k: usize,
    /// Padding index of each cloud, `[ref, src]`.
    pub pad: [u32; 2],
}

impl Hybrid {
    /// Entry count `P`.
    pub fn len(&self) -> usize {
        self.ref_index.len()
    }

    /// Whether there is no entry.
    pub fn is_empty(&self) -> bool {
        self.ref_index.is_empty()
    }

    /// Kind of entry `p`.
    pub fn kind(&self, p: usize) -> Kind {
        if p < self.num_superpoint {
            Kind::Superpoint
        } else {
            Kind::Skeleton
        }
    }
}

/// The matching input of one cloud.
#[derive(Debug, Clone)]
pub struct MatchCloud<'a> {
    /// Fine points (level 1).
    pub fine: &'a [Point],
    /// Nodes (coarsest level).
    pub nodes: &'a [Point],
    /// L2-normalised node features `H` `[nodes, w]`.
    pub feats: Tensor<2>,
    /// Skeleton points (empty without a skeleton branch).
    pub skeleton: &'a [Point],
    /// L2-normalised skeletal features `H_s` `[N_s, w]` (`None` without a skeleton branch).
    pub skeleton_feats: Option<Tensor<2>>,
}

/// Skeletal matching and its denoising.
#[derive(Debug, Clone, PartialEq)]
pub struct Skeletal {
    /// `C_s`: top `N_cs` of `H_s^ref × H_s^src`.
    pub selection: Selection,
    /// Spectral denoising of `C_s`.
    pub spectral: Spectral,
}

/// The matching stage of both clouds.
#[derive(Debug, Clone, PartialEq)]
pub struct Matching {
    /// Partitions `[ref, src]`.
    pub partitions: [Partition; 2],
    /// Superpoint selection `C`.
    pub superpoint: Selection,
    /// Skeletal sets (skeleton models).
    pub skeletal: Option<Skeletal>,
    /// The hybrid set and its patches.
    pub hybrid: Hybrid,
}

fn input(msg: String) -> ReferenceError {
    ReferenceError::Input(msg)
}

fn check_finite(what: &str, points: &[Point]) -> Result<()> {
    match points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        Some(i) => Err(input(format!("{what}: point {i} is not finite"))),
        None => Ok(()),
    }
}

/// Expanded squared distances (facts §5.2) of `left` (rows) against `right` (columns) as an
/// `[rows, cols]` tensor, computed by the shared geometry helper.
fn expanded_keys(left: &[Point], right: &[Point], device: &Device) -> Tensor<2> {
    let (mut ll, mut rr) = (vec![0f32; left.len()], vec![0f32; right.len()]);
    sq_norms(left, &mut ll);
    sq_norms(right, &mut rr);
    let mut keys = Vec::with_capacity(left.len() * right.len());
    for (a, &aa) in left.iter().zip(&ll) {
        for (b, &bb) in right.iter().zip(&rr) {
            keys.push(expanded_sq_distance(a, b, aa, bb));
        }
    }
    tensor_f32(keys, [left.len(), right.len()], device)
}

/// `point_to_node_partition(fine, nodes, k)` (facts §5.2): nearest node of every point by the
/// expanded distance (first on ties), each node's `K` own points nearest first (ties by point
/// index), padded with `N_f`. Errors on no nodes, fewer than `K` points, `K = 0` or
/// non-finite coordinates.
pub fn partition(fine: &[Point], nodes: &[Point], k: usize, device: &Device) -> Result<Partition> {
    let (nf, m) = (fine.len(), nodes.len());
    if m == 0 || k == 0 || nf < k {
        return Err(input(format!(
            "partition of {nf} fine points into {m} nodes with patches of {k}"
        )));
    }
    check_finite("nodes", nodes)?;
    check_finite("fine points", fine)?;
    let keys = expanded_keys(nodes, fine, device);
    let owner = first_argmin(keys.clone(), 0);
    let point_to_node: Vec<u32> = read_i64(owner.clone(), "point_to_node")?
        .into_iter()
        .map(|i| i as u32)
        .collect();
    let mut node_sizes = vec![0u32; m];
    for &o in &point_to_node {
        let slot = node_sizes
            .get_mut(o as usize)
            .ok_or_else(|| input("a fine point without a nearest node".into()))?;
        *slot += 1;
    }
    // Keys of points owned by another node become +∞, so each row's own points come first.
    let rows = Tensor::<1, Int>::arange(0..m as i64, device).reshape([m, 1]);
    let foreign = owner.expand([m, nf]).not_equal(rows.expand([m, nf]));
    let order = smallest_per_row(keys.mask_fill(foreign, f32::INFINITY), k)?;
    let mut knn = Vec::with_capacity(m * k);
    for (row, &size) in order.chunks_exact(k).zip(&node_sizes) {
        for (t, &j) in row.iter().enumerate() {
            knn.push(if t < size as usize { j } else { nf as u32 });
        }
    }
    Ok(Partition {
        point_to_node,
        node_sizes,
        knn,
        k,
    })
}

/// Superpoint matching (facts §5.3) of `reference` `[n, w]` against `source` `[m, w]`
/// (L2-normalised rows) over the rows marked valid: `S = exp(−max(2 − 2 A Bᵀ, 0))`, dually
/// normalised `(S / Σ_j S) ⊙ (S / Σ_i S)` when `dual`, the top `min(k_max, n′ m′)` flat.
pub fn superpoint_matching(
    reference: Tensor<2>,
    ref_valid: &[bool],
    source: Tensor<2>,
    src_valid: &[bool],
    k_max: usize,
    dual: bool,
) -> Result<Selection> {
    let device = reference.device();
    let ([n, w], [m, w2]) = (reference.dims(), source.dims());
    if ref_valid.len() != n || src_valid.len() != m || w != w2 {
        return Err(input(format!(
            "matching {n}×{w} against {m}×{w2} features with {} and {} masks",
            ref_valid.len(),
            src_valid.len()
        )));
    }
    let kept = |valid: &[bool]| -> Vec<u32> {
        (0..valid.len() as u32)
            .filter(|&i| valid[i as usize])
            .collect()
    };
    let (kept_ref, kept_src) = (kept(ref_valid), kept(src_valid));
    if kept_ref.is_empty() || kept_src.is_empty() {
        return Err(input("a matching side without a valid row".into()));
    }
    let rows = |v: &[u32]| {
        let idx: Vec<i64> = v.iter().map(|&i| i64::from(i)).collect();
        tensor_int(idx, [v.len()], &device)
    };
    let a = reference.select(0, rows(&kept_ref));
    let b = source.select(0, rows(&kept_src));
    let (nk, mk) = (kept_ref.len(), kept_src.len());
    let sq = a.matmul(b.transpose()).mul_scalar(-2.0).add_scalar(2.0);
    let s = sq.clamp_min(0.0).neg().exp();
    let scores = if dual {
        let row = s.clone().sum_dim(1);
        let col = s.clone().sum_dim(0);
        (s.clone() / row) * (s / col)
    } else {
        s
    };
    let matrix = read_f32(scores.clone(), "matching scores")?;
    let top = largest(scores.reshape([nk * mk]), k_max.min(nk * mk))?;
    let (mut ref_index, mut src_index, mut score) = (Vec::new(), Vec::new(), Vec::new());
    for (flat, v) in top {
        let flat = flat as usize;
        ref_index.push(kept_ref[flat / mk]);
        src_index.push(kept_src[flat % mk]);
        score.push(v);
    }
    Ok(Selection {
        ref_index,
        src_index,
        score,
        kept_ref,
        kept_src,
        matrix,
    })
}

/// Spectral denoising (spec §4) of the skeletal pairs `(ref_index[a], src_index[a])`: the
/// compatibility `M`, its principal eigenvector by power iteration from `1/√n` (each step
/// `x ← Mx / ‖Mx‖₂`, stop after the step with `‖Δx‖∞ < 1e-6` or after 100; `Mx = 0` gives
/// `x = 0`), then greedy acceptance of at most `keep` pairs.
pub fn spectral_denoising(
    ref_skeleton: &[Point],
    src_skeleton: &[Point],
    ref_index: &[u32],
    src_index: &[u32],
    tau: f32,
    keep: usize,
    device: &Device,
) -> Result<Spectral> {
    let n = ref_index.len();
    if src_index.len() != n {
        return Err(input("skeletal index lists of different lengths".into()));
    }
    if n == 0 {
        return Ok(Spectral {
            compatibility: Vec::new(),
            eigenvector: Vec::new(),
            iterations: 0,
            accepted: Vec::new(),
        });
    }
    let gather = |points: &[Point], index: &[u32]| -> Result<Tensor<2>> {
        let rows = index
            .iter()
            .map(|&i| points.get(i as usize).copied())
            .collect::<Option<Vec<Point>>>()
            .ok_or_else(|| input("skeletal index past the skeleton".into()))?;
        Ok(points_tensor(&rows, device))
    };
    let distances = |p: Tensor<2>| -> Tensor<2> {
        let diff = p.clone().reshape([n, 1, 3]) - p.reshape([1, n, 3]);
        diff.square().sum_dim(2).sqrt().reshape([n, n])
    };
    let d_ref = distances(gather(ref_skeleton, ref_index)?);
    let d_src = distances(gather(src_skeleton, src_index)?);
    let e = (d_ref - d_src).div_scalar(tau);
    let diagonal = Tensor::<2, Int>::eye(n, device).equal_elem(1);
    let m = e
        .square()
        .neg()
        .add_scalar(1.0)
        .clamp_min(0.0)
        .mask_fill(diagonal, 0.0);

    let mut x = Tensor::<2>::full([n, 1], 1.0 / (n as f32).sqrt(), device);
    let mut iterations = 0;
    for _ in 0..POWER_ITERATIONS {
        iterations += 1;
        let y = m.clone().matmul(x.clone());
        let norm = read_f32(y.clone().square().sum().sqrt(), "power norm")?[0];
        if norm.is_nan() || norm <= 0.0 {
            x = x.zeros_like();
            break;
        }
        let next = y.div_scalar(norm);
        let delta = read_f32((next.clone() - x).abs().max(), "power step")?[0];
        x = next;
        if delta < POWER_TOLERANCE {
            break;
        }
    }
    let compatibility = read_f32(m, "compatibility")?;
    let eigenvector = read_f32(x, "eigenvector")?;

    // Greedy acceptance: the largest x among the candidates (ties to the smaller position),
    // then every candidate sharing a skeleton index with it or incompatible with it goes.
    let mut alive = vec![true; n];
    let mut accepted = Vec::new();
    while accepted.len() < keep {
        let mut best: Option<usize> = None;
        for a in (0..n).filter(|&a| alive[a]) {
            if best.is_none_or(|b| eigenvector[a] > eigenvector[b]) {
                best = Some(a);
            }
        }
        let Some(a) = best else { break };
        let xa = eigenvector[a];
        if xa.is_nan() || xa <= 0.0 {
            break;
        }
        accepted.push(a as u32);
        alive[a] = false;
        for b in 0..n {
            if alive[b]
                && (ref_index[b] == ref_index[a]
                    || src_index[b] == src_index[a]
                    || compatibility[a * n + b] == 0.0)
            {
                alive[b] = false;
            }
        }
    }
    Ok(Spectral {
        compatibility,
        eigenvector,
        iterations,
        accepted,
    })
}

/// The `K` fine points nearest to each of `centres` by the expanded distance (the centre as
/// the left operand), ascending, ties by index; padded with `N_f` only when the cloud has
/// fewer than `K` points (`centres × K` row-major).
pub fn nearest_fine_points(
    fine: &[Point],
    centres: &[Point],
    k: usize,
    device: &Device,
) -> Result<Vec<u32>> {
    if centres.is_empty() || k == 0 {
        return Ok(Vec::new());
    }
    let nf = fine.len();
    if nf == 0 {
        return Ok(vec![0; centres.len() * k]);
    }
    let order = smallest_per_row(expanded_keys(centres, fine, device), k)?;
    let found = k.min(nf);
    let mut out = Vec::with_capacity(centres.len() * k);
    for row in order.chunks_exact(found) {
        out.extend_from_slice(row);
        out.extend(std::iter::repeat_n(nf as u32, k - found));
    }
    Ok(out)
}

/// Runs the matching stage on `[ref, src]` (facts §5.2–5.3, spec §4): partitions, superpoint
/// matching over non-empty nodes, with a skeleton branch the skeletal matching, spectral
/// denoising and hybrid set (the `m = min(N_k, |C′_s|, |C|)` lowest-scoring superpoint
/// entries — the last ones — replaced by the first `m` accepted skeletal pairs), then every
/// entry's patch pair.
pub fn match_coarse(config: &ModelConfig, clouds: [MatchCloud<'_>; 2]) -> Result<Matching> {
    config.validate().map_err(ReferenceError::Config)?;
    let device = clouds[0].feats.device();
    let k = config.matching.num_points_in_patch as usize;
    let w = config.transformer.output_dim as usize;
    let ns = config.skeleton.num_skeleton as usize;
    for (name, c) in ["ref", "src"].iter().zip(&clouds) {
        let dims = c.feats.dims();
        if dims != [c.nodes.len(), w] {
            return Err(input(format!(
                "{name}: node features {dims:?} for {} nodes of width {w}",
                c.nodes.len()
            )));
        }
        let skel_dims = c.skeleton_feats.as_ref().map(|f| f.dims());
        let expected = config.has_skeleton().then_some([ns, w]);
        if c.skeleton.len() != if config.has_skeleton() { ns } else { 0 } || skel_dims != expected {
            return Err(input(format!(
                "{name}: {} skeleton points with features {skel_dims:?}, expected N_s = {ns}",
                c.skeleton.len()
            )));
        }
        check_finite(&format!("{name} skeleton"), c.skeleton)?;
    }
    let partitions = [
        partition(clouds[0].fine, clouds[0].nodes, k, &device)?,
        partition(clouds[1].fine, clouds[1].nodes, k, &device)?,
    ];
    let masks =
        |p: &Partition| -> Vec<bool> { (0..p.node_sizes.len()).map(|m| p.node_mask(m)).collect() };
    let nc = config.matching.num_correspondences as usize;
    let dual = config.matching.dual_normalization;
    let superpoint = superpoint_matching(
        clouds[0].feats.clone(),
        &masks(&partitions[0]),
        clouds[1].feats.clone(),
        &masks(&partitions[1]),
        nc,
        dual,
    )?;

    let skeletal = match (&clouds[0].skeleton_feats, &clouds[1].skeleton_feats) {
        (Some(a), Some(b)) if config.has_skeleton() => {
            let all = vec![true; ns];
            let selection = superpoint_matching(
                a.clone(),
                &all,
                b.clone(),
                &all,
                config.skeleton.num_correspondences as usize,
                dual,
            )?;
            let spectral = spectral_denoising(
                clouds[0].skeleton,
                clouds[1].skeleton,
                &selection.ref_index,
                &selection.src_index,
                config.skeleton.spectral_tau,
                config.skeleton.num_kept as usize,
                &device,
            )?;
            Some(Skeletal {
                selection,
                spectral,
            })
        }
        _ => None,
    };

    let mut ref_index = superpoint.ref_index.clone();
    let mut src_index = superpoint.src_index.clone();
    let mut score = superpoint.score.clone();
    let len = ref_index.len();
    let mut num_superpoint = len;
    if let Some(s) = &skeletal {
        let m = s.spectral.accepted.len().min(len);
        num_superpoint = len - m;
        for (slot, &a) in (num_superpoint..len).zip(&s.spectral.accepted) {
            let a = a as usize;
            ref_index[slot] = s.selection.ref_index[a];
            src_index[slot] = s.selection.src_index[a];
            score[slot] = s.selection.score[a];
        }
    }

    let mut patches = [Vec::with_capacity(len * k), Vec::with_capacity(len * k)];
    for (c, (out, indices)) in patches.iter_mut().zip([&ref_index, &src_index]).enumerate() {
        let part = &partitions[c];
        for &i in &indices[..num_superpoint] {
            let row = part
                .knn
                .get(i as usize * k..(i as usize + 1) * k)
                .ok_or_else(|| input("node index past the partition".into()))?;
            out.extend_from_slice(row);
        }
        let centres = indices[num_superpoint..]
            .iter()
            .map(|&i| clouds[c].skeleton.get(i as usize).copied())
            .collect::<Option<Vec<Point>>>()
            .ok_or_else(|| input("skeleton index past the skeleton".into()))?;
        out.extend(nearest_fine_points(clouds[c].fine, &centres, k, &device)?);
    }
    let [ref_patches, src_patches] = patches;
    let hybrid = Hybrid {
        ref_index,
        src_index,
        score,
        num_superpoint,
        ref_patches,
        src_patches,
        k,
        pad: [clouds[0].fine.len() as u32, clouds[1].fine.len() as u32],
    };
    Ok(Matching {
        partitions,
        superpoint,
        skeletal,
        hybrid,
    })
}
