//! Properties of the registration stage (facts §5.4–5.6): the optimal-transport marginals, the
//! exp-domain path against the log domain, the early stop, weighted Kabsch on exact rigid data
//! (with the eps shrink of the centroids), local-to-global registration on synthetic patch
//! sets, the correspondence capacity and typed errors on bad input.

use proptest::prelude::*;
use speal_core::error::{CloudId, Resource};
use speal_core::input::Point;
use speal_core::registration::kabsch::{IDENTITY, Transform, apply, residual, weighted_kabsch};
use speal_core::registration::optimal_transport::{
    MASKED, OtPath, OtProblem, OtScratch, SinkhornMode, VECTORS, optimal_transport,
};
use speal_core::registration::{FineCloud, Observed, PatchPairs, Registration, plan, register};
use speal_core::workspace::{Capacity, Carver};
use speal_core::{Error, ModelConfig};
use speal_exporter::blob::SplitMix64;
use speal_testkit::{Tol, check};

/// Element-wise tolerance of the registration outputs, |a − b| ≤ TOL·max(1, |b|).
const TOL: f32 = 1e-4;
/// The fast path's documented agreement with the log domain.
const OT_TOL: f32 = 1e-5;

// ---------------------------------------------------------------------------------------------
// Optimal transport
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Clone)]
struct Problem {
    k: usize,
    scores: Vec<f32>,
    ref_valid: Vec<bool>,
    src_valid: Vec<bool>,
    alpha: f32,
}

struct Solved {
    q: Vec<f32>,
    s: Vec<f32>,
    path: OtPath,
}

fn solve(p: &Problem, mode: SinkhornMode, iterations: u32) -> Solved {
    let n = p.k + 1;
    let (mut kernel, mut kernel_t) = (vec![0f32; n * n], vec![0f32; n * n]);
    let mut vectors = vec![0f64; VECTORS * n];
    let (mut q, mut s) = (vec![0f32; n * n], vec![0f32; p.k * p.k]);
    let problem = OtProblem {
        scores: &p.scores,
        ref_valid: &p.ref_valid,
        src_valid: &p.src_valid,
        alpha: p.alpha,
        iterations,
    };
    let mut scratch = OtScratch {
        kernel: &mut kernel,
        kernel_t: &mut kernel_t,
        vectors: &mut vectors,
    };
    let path = optimal_transport(mode, &problem, &mut scratch, &mut q, &mut s).unwrap();
    Solved { q, s, path }
}

/// Masks with at least one valid slot.
fn arb_mask(k: usize) -> impl Strategy<Value = Vec<bool>> {
    prop::collection::vec(prop::bool::weighted(0.7), k).prop_map(|mut m| {
        if !m.contains(&true) {
            m[0] = true;
        }
        m
    })
}

/// Problems of up to `max_k` slots with scores uniform in ±`spread` and α in ±`alpha`.
fn arb_problem(
    max_k: usize,
    spread: std::ops::RangeInclusive<f32>,
    alpha: f32,
) -> impl Strategy<Value = Problem> {
    (1..=max_k, spread).prop_flat_map(move |(k, spread)| {
        (
            prop::collection::vec(-spread..=spread, k * k),
            arb_mask(k),
            arb_mask(k),
            -alpha..=alpha,
        )
            .prop_map(move |(scores, ref_valid, src_valid, alpha)| Problem {
                k,
                scores,
                ref_valid,
                src_valid,
                alpha,
            })
    })
}

fn slot_ok(mask: &[bool], i: usize) -> bool {
    mask.get(i).copied().unwrap_or(true)
}

/// exp(Q) has unit row sums on valid rows, n_c on the dustbin row, unit column sums on valid
/// columns and n_r on the dustbin column; invalid rows and columns stay at about −1e12, and the
/// K × K output is exp(Q) there (facts §5.4, verified there).
fn check_marginals(p: &Problem, sol: &Solved) -> Result<(), TestCaseError> {
    let (k, n) = (p.k, p.k + 1);
    let nr = p.ref_valid.iter().filter(|&&v| v).count() as f64;
    let nc = p.src_valid.iter().filter(|&&v| v).count() as f64;
    let cell = |i: usize, j: usize| sol.q[i * n + j];
    for i in 0..n {
        for j in 0..n {
            let ok = slot_ok(&p.ref_valid, i) && slot_ok(&p.src_valid, j);
            if !ok {
                prop_assert!(
                    cell(i, j) < -1e11,
                    "masked cell ({i}, {j}) = {}",
                    cell(i, j)
                );
            }
            if i < k && j < k {
                let want = if ok { cell(i, j).exp() } else { 0.0 };
                let got = sol.s[i * k + j];
                prop_assert!((got - want).abs() <= 1e-6, "S({i}, {j}) {got} vs {want}");
            }
        }
    }
    for i in (0..n).filter(|&i| slot_ok(&p.ref_valid, i)) {
        let sum: f64 = (0..n).map(|j| (cell(i, j) as f64).exp()).sum();
        let want = if i == k { nc } else { 1.0 };
        prop_assert!(
            (sum - want).abs() <= OT_TOL as f64 * want,
            "row {i}: {sum} vs {want}"
        );
    }
    for j in (0..n).filter(|&j| slot_ok(&p.src_valid, j)) {
        let sum: f64 = (0..n).map(|i| (cell(i, j) as f64).exp()).sum();
        let want = if j == k { nr } else { 1.0 };
        prop_assert!(
            (sum - want).abs() <= OT_TOL as f64 * want,
            "column {j}: {sum} vs {want}"
        );
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Scores of moderate spread converge well within the 100 iterations, so both marginals hold.
    #[test]
    fn transport_marginals(p in arb_problem(16, 0.1f32..=1.5, 1.5)) {
        for mode in [SinkhornMode::Log, SinkhornMode::Fast] {
            let sol = solve(&p, mode, 100);
            check_marginals(&p, &sol)?;
        }
    }

    /// The exp-domain path agrees with the log domain on valid cells within 1e-5·max(1, |Q|)
    /// and on exp(Q′) within 1e-5, also on spreads far beyond the f32 exp range (where only the
    /// absorption keeps the scalings finite), and never needs the fallback on finite input.
    #[test]
    fn fast_path_matches_log_domain(p in arb_problem(16, 0.1f32..=300.0, 8.0)) {
        let (k, n) = (p.k, p.k + 1);
        let slow = solve(&p, SinkhornMode::Log, 100);
        prop_assert_eq!(slow.path, OtPath::Log { fallback: false });
        let fast = solve(&p, SinkhornMode::Fast, 100);
        prop_assert!(matches!(fast.path, OtPath::Exp { .. }), "{:?}", fast.path);
        for i in (0..n).filter(|&i| slot_ok(&p.ref_valid, i)) {
            let valid: Vec<usize> = (0..n).filter(|&j| slot_ok(&p.src_valid, j)).collect();
            let fast_row: Vec<f32> = valid.iter().map(|&j| fast.q[i * n + j]).collect();
            let slow_row: Vec<f32> = valid.iter().map(|&j| slow.q[i * n + j]).collect();
            check(&format!("Q({i}, valid columns)"), &fast_row, &slow_row, Tol::scaled(OT_TOL.into()))?;
        }
        for (c, (a, b)) in fast.s.iter().zip(&slow.s).enumerate() {
            prop_assert!((a - b).abs() <= OT_TOL, "S({}, {}): fast {a} vs log {b}", c / k, c % k);
        }
    }
}

/// The exp domain stops early only at a fixed point of its f32 iteration: solving with exactly
/// the iterations it reports, or with many more, gives bit-identical output. Some problems must
/// stop early (or the property would be vacuous).
#[test]
fn early_stop_is_a_fixed_point() {
    let mut rng = SplitMix64(7);
    let mut early = 0;
    for case in 0..40 {
        let k = 2 + case % 15;
        let spread = 0.5 + 4.0 * (case % 5) as f32;
        let problem = Problem {
            k,
            scores: (0..k * k).map(|_| spread * rng.next_f32()).collect(),
            ref_valid: (0..k).map(|i| i == 0 || rng.next_f32() < 0.6).collect(),
            src_valid: (0..k).map(|j| j == 0 || rng.next_f32() < 0.6).collect(),
            alpha: rng.next_f32(),
        };
        let full = solve(&problem, SinkhornMode::Fast, 100);
        let OtPath::Exp { iterations } = full.path else {
            panic!("case {case}: {:?}", full.path)
        };
        if iterations == 100 {
            continue;
        }
        early += 1;
        for again in [iterations, 160] {
            let other = solve(&problem, SinkhornMode::Fast, again);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&other.q),
                bits(&full.q),
                "case {case}: Q with {again} iterations"
            );
            assert_eq!(
                bits(&other.s),
                bits(&full.s),
                "case {case}: S with {again} iterations"
            );
        }
    }
    assert!(early > 10, "only {early} of 40 problems stopped early");
}

/// A non-finite score on a valid cell sends the fast path to the log domain; on a masked cell
/// it is never read. A pair without a valid slot on one side has no valid cell.
#[test]
fn transport_edge_cases() {
    let k = 3;
    let mut p = Problem {
        k,
        scores: vec![0.5; k * k],
        ref_valid: vec![true, false, true],
        src_valid: vec![true, true, true],
        alpha: 1.0,
    };
    p.scores[k + 2] = f32::NAN; // row 1 is masked
    assert!(matches!(
        solve(&p, SinkhornMode::Fast, 100).path,
        OtPath::Exp { .. }
    ));
    p.scores[2] = f32::INFINITY;
    assert_eq!(
        solve(&p, SinkhornMode::Fast, 100).path,
        OtPath::Log { fallback: true }
    );
    let empty = Problem {
        src_valid: vec![false; k],
        ..p.clone()
    };
    for mode in [SinkhornMode::Log, SinkhornMode::Fast] {
        let sol = solve(&empty, mode, 100);
        assert_eq!(sol.path, OtPath::Empty);
        assert!(sol.q.iter().all(|&x| x == MASKED));
        assert!(sol.s.iter().all(|&x| x == 0.0));
    }
}

// ---------------------------------------------------------------------------------------------
// Weighted Kabsch
// ---------------------------------------------------------------------------------------------

/// A rotation matrix from a non-zero quaternion (f64).
fn rotation(q: [f64; 4]) -> [[f64; 3]; 3] {
    let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    let [w, x, y, z] = q.map(|v| v / n);
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

fn transform(r: &[[f64; 3]; 3], t: [f64; 3]) -> Transform {
    let mut out = IDENTITY;
    for k in 0..3 {
        for l in 0..3 {
            out[k][l] = r[k][l] as f32;
        }
        out[k][3] = t[k] as f32;
    }
    out
}

/// R y + t in f64, rounded to f32.
fn rigid(r: &[[f64; 3]; 3], t: [f64; 3], y: &Point) -> Point {
    core::array::from_fn(|k| {
        (r[k][0] * y[0] as f64 + r[k][1] * y[1] as f64 + r[k][2] * y[2] as f64 + t[k]) as f32
    })
}

/// The 16 entries within `TOL` ([`Tol::scaled`]).
fn close_transform(got: &Transform, want: &Transform, what: &str) -> Result<(), TestCaseError> {
    check(
        what,
        got.as_flattened(),
        want.as_flattened(),
        Tol::scaled(TOL.into()),
    )?;
    Ok(())
}

fn arb_rigid() -> impl Strategy<Value = ([[f64; 3]; 3], [f64; 3])> {
    (
        prop::array::uniform4(-1.0f64..1.0),
        prop::array::uniform3(-10.0f64..10.0),
    )
        .prop_filter("quaternion away from 0", |(q, _)| {
            q.iter().map(|x| x * x).sum::<f64>() > 0.01
        })
        .prop_map(|(q, t)| (rotation(q), t))
}

fn arb_points(n: std::ops::Range<usize>) -> impl Strategy<Value = Vec<Point>> {
    prop::collection::vec(prop::array::uniform3(-3.0f32..3.0), n)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    /// Noiseless rigid data: the rotation comes back exactly and the translation shrunk by
    /// s = Σw / (Σw + 1e-5), the eps effect of facts §5.6. The src points are centred on their
    /// weighted centroid, so the eps leaves H = M Rᵀ (M symmetric) and the rotation exact for any
    /// total weight; with the smallest weights here s is far from 1, so a solver without the eps
    /// fails.
    #[test]
    fn kabsch_recovers_rigid_motion(
        (r, t) in arb_rigid(),
        y in arb_points(6..40),
        w in prop::collection::vec(0.01f32..1.0, 40),
        scale in prop::sample::select(vec![1e-4f32, 1e-2, 1.0, 1e3]),
    ) {
        let w: Vec<f32> = w[..y.len()].iter().map(|&v| v * scale).collect();
        let sum: f64 = w.iter().map(|&v| v as f64).sum();
        let centre: [f64; 3] = core::array::from_fn(|a| {
            y.iter().zip(&w).map(|(p, &v)| p[a] as f64 * v as f64).sum::<f64>() / sum
        });
        let y: Vec<Point> = y
            .iter()
            .map(|p| core::array::from_fn(|a| (p[a] as f64 - centre[a]) as f32))
            .collect();
        let x: Vec<Point> = y.iter().map(|p| rigid(&r, t, p)).collect();
        let s = sum / (sum + 1e-5);
        let got = weighted_kabsch(&x, &y, &w);
        close_transform(&got, &transform(&r, t.map(|v| v * s)), "T")?;
    }

    /// The same on uncentred points with weights of order 1: the rotation is perturbed only at
    /// second order in 1 − s.
    #[test]
    fn kabsch_recovers_rigid_motion_uncentred(
        (r, t) in arb_rigid(),
        y in arb_points(6..40),
        w in prop::collection::vec(0.2f32..2.0, 40),
    ) {
        let w = &w[..y.len()];
        let x: Vec<Point> = y.iter().map(|p| rigid(&r, t, p)).collect();
        let sum: f64 = w.iter().map(|&v| v as f64).sum();
        let s = sum / (sum + 1e-5);
        close_transform(&weighted_kabsch(&x, &y, w), &transform(&r, t.map(|v| v * s)), "T")?;
    }

    /// Scaling the weights changes nothing but the eps shrink; negative weights count as 0.
    #[test]
    fn kabsch_weight_scaling_and_sign(
        (r, t) in arb_rigid(),
        y in arb_points(8..30),
        w in prop::collection::vec(0.5f32..2.0, 30),
        c in 0.5f32..50.0,
    ) {
        let x: Vec<Point> = y.iter().map(|p| rigid(&r, t, p)).collect();
        let w = &w[..y.len()];
        let a = weighted_kabsch(&x, &y, w);
        let scaled: Vec<f32> = w.iter().map(|&v| v * c).collect();
        let b = weighted_kabsch(&x, &y, &scaled);
        let shrink = |f: f32| {
            let sum: f64 = w.iter().map(|&v| (v * f) as f64).sum();
            sum / (sum + 1e-5)
        };
        let mut want = a;
        for row in want.iter_mut().take(3) {
            row[3] = (row[3] as f64 * shrink(c) / shrink(1.0)) as f32;
        }
        close_transform(&b, &want, "T(c·w)")?;
        // Negative weights are dropped: the same estimate as with those weights at 0.
        let signed: Vec<f32> = w.iter().enumerate().map(|(i, &v)| if i % 3 == 0 { -v } else { v }).collect();
        let zeroed: Vec<f32> = signed.iter().map(|&v| v.max(0.0)).collect();
        prop_assert_eq!(weighted_kabsch(&x, &y, &signed), weighted_kabsch(&x, &y, &zeroed));
    }
}

/// The eps shrink, on numbers: eight correspondences of weight 0.01, pure translation.
#[test]
fn kabsch_eps_shrinks_the_translation() {
    let y: Vec<Point> = (0..8)
        .map(|i| [(i % 2) as f32, ((i / 2) % 2) as f32, (i / 4) as f32])
        .collect();
    let t = [10.0f32, -5.0, 3.0];
    let x: Vec<Point> = y
        .iter()
        .map(|p| [p[0] + t[0], p[1] + t[1], p[2] + t[2]])
        .collect();
    let got = weighted_kabsch(&x, &y, &[0.01; 8]);
    let s = 0.08f64 / (0.08 + 1e-5);
    for k in 0..3 {
        let shrunk = (t[k] as f64 * s) as f32;
        assert!((got[k][3] - shrunk).abs() <= 1e-6 * t[k].abs(), "{got:?}");
        assert!(
            (got[k][3] - t[k]).abs() >= 1e-4 * t[k].abs(),
            "no shrink: {got:?}"
        );
        for l in 0..3 {
            let e = if k == l { 1.0 } else { 0.0 };
            assert!((got[k][l] - e).abs() <= 1e-6, "{got:?}");
        }
    }
}

fn assert_proper_rotation(t: &Transform) {
    assert!(t.iter().flatten().all(|v| v.is_finite()), "{t:?}");
    for a in 0..3 {
        for b in 0..3 {
            let dot: f32 = (0..3).map(|k| t[k][a] * t[k][b]).sum();
            let e = if a == b { 1.0 } else { 0.0 };
            assert!((dot - e).abs() <= 1e-5, "not orthonormal: {t:?}");
        }
    }
    let r = |k: usize, l: usize| t[k][l];
    let det = r(0, 0) * (r(1, 1) * r(2, 2) - r(1, 2) * r(2, 1))
        - r(0, 1) * (r(1, 0) * r(2, 2) - r(1, 2) * r(2, 0))
        + r(0, 2) * (r(1, 0) * r(2, 1) - r(1, 1) * r(2, 0));
    assert!((det - 1.0).abs() <= 1e-5, "det {det}: {t:?}");
    assert_eq!(t[3], [0.0, 0.0, 0.0, 1.0]);
}

/// Zero correspondences or zero total weight: the identity (facts §8 item 36). Collinear,
/// coincident and planar-mirrored sets, and NaN weights (counted as 0): a finite proper
/// rotation, never NaN.
#[test]
fn kabsch_degenerate_inputs() {
    assert_eq!(weighted_kabsch(&[], &[], &[]), IDENTITY);
    let y: Vec<Point> = (0..5).map(|i| [i as f32, 2.0 * i as f32, 1.0]).collect();
    let x: Vec<Point> = y.iter().map(|p| [p[1], -p[0], p[2] + 4.0]).collect();
    assert_eq!(weighted_kabsch(&x, &y, &[0.0; 5]), IDENTITY);
    assert_eq!(weighted_kabsch(&x, &y, &[-1.0; 5]), IDENTITY);
    let collinear = weighted_kabsch(&x, &y, &[1.0; 5]);
    assert_proper_rotation(&collinear);
    // The line direction itself is determined: it maps onto the ref line.
    let d = apply(&collinear, &y[4]);
    let e = apply(&collinear, &y[0]);
    let dir = [d[0] - e[0], d[1] - e[1], d[2] - e[2]];
    let want = [x[4][0] - x[0][0], x[4][1] - x[0][1], x[4][2] - x[0][2]];
    for k in 0..3 {
        assert!((dir[k] - want[k]).abs() <= 1e-3, "{dir:?} vs {want:?}");
    }
    let same = vec![[1.0f32, 2.0, 3.0]; 4];
    let moved = vec![[4.0f32, 5.0, 6.0]; 4];
    let t = weighted_kabsch(&moved, &same, &[1.0; 4]);
    assert_proper_rotation(&t);
    // A mirrored planar set (the optimal orthogonal map is a reflection): det stays +1.
    let y: Vec<Point> = vec![
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [-1.0, 0.0, 0.0],
        [0.0, -2.0, 0.0],
    ];
    let x: Vec<Point> = y.iter().map(|p| [p[0], -p[1], p[2]]).collect();
    assert_proper_rotation(&weighted_kabsch(&x, &y, &[1.0; 4]));
    let x2: Vec<Point> = y.iter().map(|p| [-p[0], p[1], -p[2]]).collect();
    assert_proper_rotation(&weighted_kabsch(&x2, &y, &[1.0, f32::NAN, 1.0, 1.0]));
    assert_eq!(
        weighted_kabsch(&x2, &y, &[1.0, f32::NAN, 1.0, 1.0]),
        weighted_kabsch(&x2, &y, &[1.0, 0.0, 1.0, 1.0])
    );
}

// ---------------------------------------------------------------------------------------------
// Local-to-global registration
// ---------------------------------------------------------------------------------------------

/// Fine feature width of the synthetic scenes.
const WIDTH: u16 = 16;

fn scene_config(k: usize) -> ModelConfig {
    let mut c = ModelConfig::geotransformer_3dmatch().small();
    c.matching.num_points_in_patch = k as u16;
    c.backbone.output_dim = WIDTH;
    c.validate().unwrap();
    c
}

/// A synthetic patch set: `sizes[p]` true pairs in patch pair p, ref = R·src + t. Each point of
/// a group carries the one-hot feature of its slot within the group (the same on both sides),
/// so C_p is 12 on true pairs and 0 elsewhere; the two clouds list their points in different
/// orders, patches list them shuffled and padded with N_f.
#[derive(Debug, Clone)]
struct Scene {
    config: ModelConfig,
    points: [Vec<Point>; 2],
    feats: [Vec<f32>; 2],
    ref_patches: Vec<u32>,
    src_patches: Vec<u32>,
    motion: ([[f64; 3]; 3], [f64; 3]),
}

fn scene(k: usize, sizes: &[usize], motion: ([[f64; 3]; 3], [f64; 3]), seed: u64) -> Scene {
    let mut rng = SplitMix64(seed);
    let c = WIDTH as usize;
    let gamma = (12.0f32 * (c as f32).sqrt()).sqrt();
    let total: usize = sizes.iter().sum();
    let mut src = Vec::new();
    let mut src_feats = Vec::new();
    let mut slot_of = Vec::new();
    for (g, &m) in sizes.iter().enumerate() {
        let centre = [4.0 * g as f32, 0.0, 1.0];
        for slot in 0..m {
            src.push(core::array::from_fn(|a| centre[a] + rng.next_f32()));
            let mut f = vec![0.0f32; c];
            f[slot] = gamma;
            src_feats.extend(f);
            slot_of.push(slot);
        }
    }
    // The ref cloud lists the points in reverse order.
    let to_ref = |i: usize| total - 1 - i;
    let mut reference = vec![[0.0f32; 3]; total];
    let mut ref_feats = vec![0.0f32; total * c];
    for i in 0..total {
        reference[to_ref(i)] = rigid(&motion.0, motion.1, &src[i]);
        ref_feats[to_ref(i) * c..][..c].copy_from_slice(&src_feats[i * c..][..c]);
    }
    let (mut ref_patches, mut src_patches) = (Vec::new(), Vec::new());
    let mut first = 0;
    for &m in sizes {
        let mut slots: Vec<u32> = (0..k as u32).collect();
        for side in 0..2 {
            // Fisher–Yates shuffle of the slot order.
            for i in (1..k).rev() {
                let j = (rng.next_u64() % (i as u64 + 1)) as usize;
                slots.swap(i, j);
            }
            for &slot in &slots {
                let slot = slot as usize;
                let (out, index) = if side == 0 {
                    (&mut ref_patches, to_ref(first + slot))
                } else {
                    (&mut src_patches, first + slot)
                };
                out.push(if slot < m { index as u32 } else { total as u32 });
            }
        }
        first += m;
    }
    Scene {
        config: scene_config(k),
        points: [reference, src],
        feats: [ref_feats, src_feats],
        ref_patches,
        src_patches,
        motion,
    }
}

/// An owned copy of a [`Registration`].
#[derive(Debug)]
struct Outcome {
    transform: Transform,
    ref_points: Vec<Point>,
    src_points: Vec<Point>,
    scores: Vec<f32>,
    hypotheses: u32,
    inliers: u32,
}

fn run_scene(
    s: &Scene,
    cap: &Capacity,
    mode: SinkhornMode,
    observe: impl FnMut(Observed<'_>),
) -> (Result<Outcome, Error>, usize) {
    let bytes = plan::bytes(&s.config, cap);
    let mut arena = vec![0u64; bytes / 8 + 1];
    let mut carver = Carver::new(bytemuck::cast_slice_mut(&mut arena)).unwrap();
    let out = register(
        &s.config,
        cap,
        1.0,
        mode,
        [0, 1].map(|c| FineCloud {
            points: &s.points[c],
            feats: &s.feats[c],
        }),
        PatchPairs {
            ref_patches: &s.ref_patches,
            src_patches: &s.src_patches,
        },
        &mut carver,
        observe,
    );
    let taken = carver.offset();
    assert!(taken <= bytes);
    let out = out.map(|r: Registration<'_>| Outcome {
        transform: r.transform,
        ref_points: r.ref_points.to_vec(),
        src_points: r.src_points.to_vec(),
        scores: r.scores.to_vec(),
        hypotheses: r.hypotheses,
        inliers: r.inliers,
    });
    (out, taken)
}

fn arb_scene(min: usize, max: usize) -> impl Strategy<Value = Scene> {
    (4usize..=10, 2usize..=6, arb_rigid(), any::<u64>()).prop_flat_map(
        move |(k, pairs, motion, seed)| {
            prop::collection::vec(min..=max.min(k), pairs)
                .prop_map(move |sizes| scene(k, &sizes, motion, seed))
        },
    )
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]

    /// Every true pair becomes a correspondence (row-major per pair), every pair proposes a
    /// hypothesis, and the estimate is the motion (up to the eps shrink of its translation).
    #[test]
    fn lgr_recovers_a_known_motion(scene in arb_scene(3, 10)) {
        let total = scene.points[0].len();
        let cap = Capacity::for_points(total as u32);
        let pairs = scene.ref_patches.len() / scene.config.matching.num_points_in_patch as usize;
        let (out, taken) = run_scene(&scene, &cap, SinkhornMode::Fast, |_| {});
        let Outcome {
            transform: t,
            ref_points: x,
            src_points: y,
            scores: w,
            hypotheses,
            inliers,
        } = out.unwrap();
        prop_assert_eq!(taken, plan::bytes(&scene.config, &cap));
        prop_assert_eq!(x.len(), total);
        prop_assert_eq!(hypotheses as usize, pairs);
        prop_assert_eq!(inliers as usize, total);
        let (r, tr) = scene.motion;
        for (i, (xc, yc)) in x.iter().zip(&y).enumerate() {
            check(&format!("x[{i}]"), xc, &rigid(&r, tr, yc), Tol::scaled(TOL.into()))?;
        }
        prop_assert!(w.iter().all(|&v| v > 0.9 && v <= 1.0 + 1e-6), "{:?}", w);
        let sum: f64 = w.iter().map(|&v| v as f64).sum();
        let s = sum / (sum + 1e-5);
        close_transform(&t, &transform(&r, tr.map(|v| v * s)), "estimate")?;
    }

    /// Pairs with fewer correspondences than the threshold propose nothing: the degenerate
    /// branch seeds the refinement with all correspondences and still recovers the motion.
    #[test]
    fn lgr_degenerate_branch(scene in arb_scene(1, 2)) {
        let total = scene.points[0].len();
        prop_assume!(total >= 4);
        let cap = Capacity::for_points(total as u32);
        let mut local = 0;
        let (out, _) = run_scene(&scene, &cap, SinkhornMode::Fast, |o| {
            if let Observed::LocalTransform { .. } = o {
                local += 1;
            }
        });
        let Outcome {
            transform: t,
            ref_points: x,
            scores: w,
            hypotheses,
            inliers,
            ..
        } = out.unwrap();
        prop_assert_eq!(local, 0);
        prop_assert_eq!(hypotheses, 0);
        prop_assert_eq!(x.len(), total);
        prop_assert_eq!(inliers as usize, total);
        let sum: f64 = w.iter().map(|&v| v as f64).sum();
        let s = sum / (sum + 1e-5);
        let (r, tr) = scene.motion;
        close_transform(&t, &transform(&r, tr.map(|v| v * s)), "estimate")?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    /// `correspondence_limit = n` below the count (facts §5.5): the returned correspondences
    /// and the chunk hypotheses are those of the unlimited run; the inliers and every
    /// refinement solve are those of the n best by score (ties by index), rebuilt here.
    #[test]
    fn correspondence_limit_verifies_on_the_best(scene in arb_scene(3, 10), frac in 0.2f64..0.9) {
        let cap = Capacity::for_points(scene.points[0].len() as u32);
        let mut free_local = Vec::new();
        let (free, _) = run_scene(&scene, &cap, SinkhornMode::Fast, |o| {
            if let Observed::LocalTransform { transform, .. } = o {
                free_local.push(*transform);
            }
        });
        let free = free.unwrap();
        let count = free.scores.len();
        let n = ((count as f64 * frac) as usize).max(1);
        prop_assume!(n < count);
        let mut limited = scene.clone();
        limited.config.registration.correspondence_limit = n as u32;
        let (mut local, mut refined) = (Vec::new(), Vec::new());
        let (out, taken) = run_scene(&limited, &cap, SinkhornMode::Fast, |o| match o {
            Observed::LocalTransform { transform, .. } => local.push(*transform),
            Observed::Refinement { transform, .. } => refined.push(*transform),
            _ => {}
        });
        let out = out.unwrap();
        prop_assert_eq!(taken, plan::bytes(&limited.config, &cap));
        prop_assert_eq!(&out.ref_points, &free.ref_points);
        prop_assert_eq!(&out.src_points, &free.src_points);
        prop_assert_eq!(&out.scores, &free.scores);
        prop_assert_eq!(&local, &free_local);
        let mut order: Vec<usize> = (0..count).collect();
        order.sort_by(|&a, &b| free.scores[b].total_cmp(&free.scores[a]).then(a.cmp(&b)));
        order.truncate(n);
        let vx: Vec<Point> = order.iter().map(|&i| free.ref_points[i]).collect();
        let vy: Vec<Point> = order.iter().map(|&i| free.src_points[i]).collect();
        let vw: Vec<f32> = order.iter().map(|&i| free.scores[i]).collect();
        let radius = limited.config.registration.acceptance_radius;
        let inside = |t: &Transform, c: usize| residual(t, &vx[c], &vy[c]) < radius;
        let inliers = |t: &Transform| (0..n).filter(|&c| inside(t, c)).count() as u32;
        let seed = match local.iter().map(inliers).max() {
            Some(best) => *local.iter().find(|t| inliers(t) == best).unwrap(),
            None => weighted_kabsch(&vx, &vy, &vw),
        };
        prop_assert_eq!(out.inliers, inliers(&seed));
        let mut t = seed;
        let steps = (limited.config.registration.num_refinement_steps as usize).max(1);
        prop_assert_eq!(refined.len(), steps);
        for want in &refined {
            let w: Vec<f32> = (0..n).map(|c| if inside(&t, c) { vw[c] } else { 0.0 }).collect();
            t = weighted_kabsch(&vx, &vy, &w);
            prop_assert_eq!(&t, want);
        }
        prop_assert_eq!(out.transform, t);
    }
}

/// More correspondences than the capacity: a typed error with the exact count, never a
/// truncated list; exactly the count fits.
#[test]
fn correspondence_capacity() {
    let motion = (rotation([1.0, 0.2, -0.3, 0.1]), [1.0, 2.0, -0.5]);
    let s = scene(8, &[5, 8, 3, 6], motion, 11);
    let needed = 22;
    let mut cap = Capacity::for_points(needed);
    cap.correspondences = needed - 1;
    let (out, _) = run_scene(&s, &cap, SinkhornMode::Fast, |_| {});
    assert_eq!(
        out.unwrap_err(),
        Error::CapacityExceeded {
            what: Resource::Correspondences,
            needed: needed as u64,
            capacity: needed as u64 - 1,
        }
    );
    cap.correspondences = needed;
    let (out, _) = run_scene(&s, &cap, SinkhornMode::Log, |_| {});
    assert_eq!(out.unwrap().ref_points.len(), needed as usize);
}

/// The observer sees every pair's matrices in order, then the hypotheses, then the
/// `num_refinement_steps` refinement solves, the last being the estimate.
#[test]
fn observer_order() {
    let motion = (rotation([0.3, 1.0, 0.2, -0.4]), [0.5, -1.0, 2.0]);
    let s = scene(6, &[4, 6, 2], motion, 5);
    let cap = Capacity::for_points(12);
    let mut log = Vec::new();
    let mut last = IDENTITY;
    let (out, _) = run_scene(&s, &cap, SinkhornMode::Fast, |o| match o {
        Observed::Scores { pair, scores } => {
            assert_eq!(scores.len(), 36);
            log.push(format!("scores{pair}"));
        }
        Observed::Transport {
            pair,
            log_assignment,
            ..
        } => {
            assert_eq!(log_assignment.len(), 49);
            log.push(format!("ot{pair}"));
        }
        Observed::Correspondences { pair, mask } => {
            let n = mask.iter().filter(|&&m| m == 1).count();
            log.push(format!("corr{pair}:{n}"));
        }
        Observed::LocalTransform { index, inliers, .. } => {
            log.push(format!("local{index}:{inliers}"))
        }
        Observed::Refinement { step, transform } => {
            last = *transform;
            log.push(format!("refine{step}"));
        }
    });
    let want = [
        "scores0",
        "ot0",
        "corr0:4",
        "scores1",
        "ot1",
        "corr1:6",
        "scores2",
        "ot2",
        "corr2:2",
        "local0:12",
        "local1:12",
        "refine0",
        "refine1",
        "refine2",
        "refine3",
        "refine4",
    ];
    assert_eq!(log, want);
    assert_eq!(out.unwrap().transform, last);
}

/// Bad input gives typed errors, never a panic; empty input gives the identity.
#[test]
fn typed_errors_and_empty_input() {
    let motion = (rotation([1.0, 0.0, 0.0, 0.0]), [0.0, 0.0, 1.0]);
    let base = scene(5, &[4, 3], motion, 3);
    let cap = Capacity::for_points(7);
    let err = |s: &Scene| {
        run_scene(s, &cap, SinkhornMode::Fast, |_| {})
            .0
            .unwrap_err()
    };

    let mut s = base.clone();
    s.ref_patches[3] = 8; // N_f = 7 is padding, 8 is out of range
    assert_eq!(err(&s), Error::Internal);
    let mut s = base.clone();
    s.src_patches.pop();
    assert_eq!(err(&s), Error::Internal);
    let mut s = base.clone();
    s.feats[0].pop();
    assert_eq!(err(&s), Error::Internal);
    let mut s = base.clone();
    s.points[1][2][1] = f32::NAN;
    assert_eq!(
        err(&s),
        Error::NonFiniteCoordinate {
            cloud: CloudId::Src,
            index: 2
        }
    );
    let mut s = base.clone();
    s.config.registration.topk = 0;
    assert_eq!(
        err(&s),
        Error::InvalidConfig {
            field: "registration.topk"
        }
    );

    // Non-finite α.
    let bytes = plan::bytes(&base.config, &cap);
    let mut arena = vec![0u64; bytes / 8 + 1];
    fn clouds(s: &Scene) -> [FineCloud<'_>; 2] {
        [0, 1].map(|c| FineCloud {
            points: &s.points[c],
            feats: &s.feats[c],
        })
    }
    let pairs = PatchPairs {
        ref_patches: &base.ref_patches,
        src_patches: &base.src_patches,
    };
    let mut carver = Carver::new(bytemuck::cast_slice_mut(&mut arena)).unwrap();
    let e = register(
        &base.config,
        &cap,
        f32::NAN,
        SinkhornMode::Fast,
        clouds(&base),
        pairs,
        &mut carver,
        |_| {},
    )
    .unwrap_err();
    assert_eq!(
        e,
        Error::InvalidConfig {
            field: "optimal_transport.alpha"
        }
    );
    // An arena one region short.
    let short = bytes - 64;
    let mut small = vec![0u8; short + 8];
    let start = small.as_ptr().align_offset(8);
    let mut carver = Carver::new(&mut small[start..start + short]).unwrap();
    let e = register(
        &base.config,
        &cap,
        1.0,
        SinkhornMode::Fast,
        clouds(&base),
        pairs,
        &mut carver,
        |_| {},
    )
    .unwrap_err();
    assert!(
        matches!(
            e,
            Error::CapacityExceeded {
                what: Resource::Bytes,
                ..
            }
        ),
        "{e:?}"
    );

    // No pairs, and pairs of padding only: no correspondences, the identity.
    for patches in [vec![], vec![7u32; 10]] {
        let mut s = base.clone();
        s.ref_patches = patches.clone();
        s.src_patches = patches;
        let mut empty = 0;
        let (out, _) = run_scene(&s, &cap, SinkhornMode::Fast, |o| {
            if let Observed::Transport { path, .. } = o {
                assert_eq!(path, OtPath::Empty);
                empty += 1;
            }
        });
        let o = out.unwrap();
        assert_eq!(empty, s.ref_patches.len() / 5);
        assert_eq!(
            (o.transform, o.ref_points.len(), o.hypotheses, o.inliers),
            (IDENTITY, 0, 0, 0)
        );
    }
}
