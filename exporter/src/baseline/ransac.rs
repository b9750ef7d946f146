//! RANSAC over feature correspondences, as Open3D's `registration_ransac_based_on_feature_matching`
//! (global registration tutorial): 3-point samples, an edge-length checker and a distance
//! checker on each sample, inliers counted among the correspondences, the iteration count cut by
//! the usual confidence bound, and a final least-squares fit over the best hypothesis' inliers.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use speal_core::input::Point;
use speal_core::registration::kabsch::{self, Transform};

/// RANSAC parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RansacParams {
    /// Inlier distance ‖T s − r‖ (metres).
    pub distance: f32,
    /// Edge-length checker: every pair of sample edges must satisfy
    /// `min(‖s_i − s_j‖, ‖r_i − r_j‖) ≥ ratio · max(…)`.
    pub edge_ratio: f32,
    /// Largest number of samples.
    pub max_iterations: u32,
    /// Stop once the probability of having drawn an all-inlier sample reaches this.
    pub confidence: f64,
    /// Seed of the sampler.
    pub seed: u64,
}

/// The outcome of [`ransac`].
#[derive(Debug, Clone, PartialEq)]
pub struct RansacResult {
    /// The estimate mapping src into ref.
    pub transform: Transform,
    /// Correspondences within [`RansacParams::distance`] under it.
    pub inliers: u32,
    /// Samples drawn.
    pub iterations: u32,
}

/// Samples needed to draw an all-inlier 3-point sample with probability `confidence` when a
/// fraction `w` of the correspondences are inliers: ⌈log(1 − confidence) / log(1 − w³)⌉.
pub fn needed_iterations(w: f64, confidence: f64) -> f64 {
    let p = w.powi(3);
    if p >= 1.0 {
        return 1.0;
    }
    if p <= 0.0 {
        return f64::INFINITY;
    }
    ((1.0 - confidence).ln() / (1.0 - p).ln()).ceil()
}

fn dist(a: &Point, b: &Point) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Inliers of `t` among `pairs` (src, ref).
pub fn count_inliers(t: &Transform, pairs: &[(Point, Point)], distance: f32) -> u32 {
    let bound = kabsch::inlier_bound(distance);
    pairs
        .iter()
        .filter(|(s, r)| kabsch::squared_residual(t, r, s) < bound)
        .count() as u32
}

fn fit(pairs: &[(Point, Point)]) -> Transform {
    let refs: Vec<Point> = pairs.iter().map(|p| p.1).collect();
    let srcs: Vec<Point> = pairs.iter().map(|p| p.0).collect();
    kabsch::weighted_kabsch(&refs, &srcs, &vec![1.0; pairs.len()])
}

/// RANSAC on the correspondences `pairs` (src point, ref point); `None` with fewer than three.
pub fn ransac(pairs: &[(Point, Point)], p: &RansacParams) -> Option<RansacResult> {
    let n = pairs.len();
    if n < 3 {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(p.seed);
    let mut best: Option<(Transform, u32)> = None;
    let mut limit = p.max_iterations as f64;
    let mut it = 0u32;
    while (it as f64) < limit {
        it += 1;
        let i = rng.random_range(0..n);
        let j = rng.random_range(0..n);
        let k = rng.random_range(0..n);
        if i == j || j == k || i == k {
            continue;
        }
        let sample = [pairs[i], pairs[j], pairs[k]];
        // Edge-length checker.
        let mut ok = true;
        for (a, b) in [(0, 1), (1, 2), (0, 2)] {
            let ds = dist(&sample[a].0, &sample[b].0);
            let dr = dist(&sample[a].1, &sample[b].1);
            if ds.min(dr) < p.edge_ratio * ds.max(dr) {
                ok = false;
            }
        }
        if !ok {
            continue;
        }
        let t = fit(&sample);
        // Distance checker: the sample itself must fit.
        if sample
            .iter()
            .any(|(s, r)| kabsch::residual(&t, r, s) >= p.distance)
        {
            continue;
        }
        let inliers = count_inliers(&t, pairs, p.distance);
        if best.is_none_or(|(_, b)| inliers > b) {
            best = Some((t, inliers));
            let need = needed_iterations(inliers as f64 / n as f64, p.confidence);
            limit = limit.min(need);
        }
    }
    let (t, inliers) = best?;
    // Least squares over the inliers; kept when it does not lose any.
    let bound = kabsch::inlier_bound(p.distance);
    let ins: Vec<(Point, Point)> = pairs
        .iter()
        .copied()
        .filter(|(s, r)| kabsch::squared_residual(&t, r, s) < bound)
        .collect();
    let refined = fit(&ins);
    let refined_inliers = count_inliers(&refined, pairs, p.distance);
    let (transform, inliers) = if refined_inliers >= inliers {
        (refined, refined_inliers)
    } else {
        (t, inliers)
    };
    Some(RansacResult {
        transform,
        inliers,
        iterations: it,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{apply_f32, axis_angle, from_f32, rre_deg, rte_m};

    #[test]
    fn confidence_bound_matches_the_formula() {
        // w = 0.5: log(0.001) / log(1 − 1/8) = 51.7… → 52.
        assert_eq!(needed_iterations(0.5, 0.999), 52.0);
        assert_eq!(needed_iterations(1.0, 0.999), 1.0);
        assert!(needed_iterations(0.0, 0.999).is_infinite());
    }

    /// A synthetic pair: 300 points, 30 % of them correct correspondences under a known
    /// transform (with 1 cm noise), the rest random outliers.
    #[test]
    fn ransac_recovers_a_transform_through_outliers() {
        let gt = axis_angle([0.2, 1.0, -0.4], 0.9, [0.5, -1.2, 0.3]);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut pairs = Vec::new();
        for c in 0..300 {
            let s: Point = [
                rng.random_range(-2.0..2.0),
                rng.random_range(-2.0..2.0),
                rng.random_range(-1.0..1.0),
            ];
            let r = if c % 10 < 3 {
                let r = apply_f32(&gt, s);
                [0, 1, 2].map(|a| r[a] + rng.random_range(-0.01..0.01))
            } else {
                [0, 1, 2].map(|_| rng.random_range(-3.0..3.0))
            };
            pairs.push((s, r));
        }
        let p = RansacParams {
            distance: 0.05,
            edge_ratio: 0.9,
            max_iterations: 100_000,
            confidence: 0.999,
            seed: 1,
        };
        let res = ransac(&pairs, &p).unwrap();
        let est = from_f32(&res.transform);
        assert!(rre_deg(&est, &gt) < 1.0, "{}", rre_deg(&est, &gt));
        assert!(rte_m(&est, &gt) < 0.03, "{}", rte_m(&est, &gt));
        // Every true correspondence is within 1.8 cm, no outlier should agree by chance often.
        assert!((85..=100).contains(&res.inliers), "{}", res.inliers);
        // The confidence bound stops far below the cap (w ≈ 0.3 needs ≈ 253 samples).
        assert!(res.iterations < 2_000, "{}", res.iterations);
        // Deterministic for a seed.
        assert_eq!(ransac(&pairs, &p).unwrap(), res);
        assert!(ransac(&pairs[..2], &p).is_none());
    }
}
