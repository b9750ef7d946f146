//! Normals and Fast Point Feature Histograms (Rusu, Blodow, Beetz, ICRA 2009).
//!
//! For a point pair (p_s, n_s), (p_t, n_t) with d = (p_t − p_s) / ‖p_t − p_s‖ the Darboux frame
//! is u = n_s, v = u × d / ‖u × d‖, w = u × v, and the pair features are
//! α = v · n_t, φ = u · d, θ = atan2(w · n_t, u · n_t). As in the paper (and the PFH paper it
//! builds on), the source of the pair is the point whose normal makes the smaller angle with the
//! line joining the two: when acos|n_t · d| < acos|n_s · d| the roles are swapped (d → −d). A
//! pair of coincident points or with n_s ∥ d has no frame and is skipped.
//!
//! SPFH(p) bins α ∈ [−1, 1], φ ∈ [−1, 1] and θ ∈ [−π, π] of the pairs (p, p_k), p_k a
//! neighbour of p, into 11 equal bins each (33 values); each 11-bin block is normalised to sum
//! to 100 (a percentage of the pairs). FPFH(p) = SPFH(p) + (1/k) Σ_k SPFH(p_k) / ω_k, with
//! ω_k = ‖p − p_k‖ and k the number of neighbours of p.
//!
//! Neighbours are hybrid radius searches (at most `max_nn` nearest within the radius, the point
//! itself excluded), as in Open3D's global registration tutorial.

use std::num::NonZero;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use speal_core::input::Point;

/// Bins per angle.
pub const BINS: usize = 11;
/// Descriptor length (three angles).
pub const DIM: usize = 3 * BINS;
/// One descriptor.
pub type Feature = [f32; DIM];

/// A kd-tree over 3-D points.
#[derive(Debug)]
pub struct PointTree(ImmutableKdTree<f32, 3>);

impl PointTree {
    /// The tree of `points` (may be empty).
    pub fn new(points: &[Point]) -> Self {
        PointTree(ImmutableKdTree::new_from_slice(points))
    }

    /// Indices of at most `max_nn` nearest points strictly within `radius` of `q`, nearest first.
    pub fn hybrid(&self, q: &Point, radius: f32, max_nn: usize) -> Vec<u32> {
        let Some(n) = NonZero::new(max_nn) else {
            return Vec::new();
        };
        if self.0.size() == 0 {
            return Vec::new();
        }
        self.0
            .nearest_n_within::<SquaredEuclidean>(q, radius * radius, n, true)
            .into_iter()
            .filter(|nn| nn.distance < radius * radius)
            .map(|nn| nn.item as u32)
            .collect()
    }

    /// The nearest point to `q`: (index, squared distance); `None` for an empty tree.
    pub fn nearest(&self, q: &Point) -> Option<(u32, f32)> {
        if self.0.size() == 0 {
            return None;
        }
        let nn = self.0.nearest_one::<SquaredEuclidean>(q);
        Some((nn.item as u32, nn.distance))
    }
}

/// Neighbour lists of every point of `points` (hybrid search, the point itself excluded).
pub fn neighbours(points: &[Point], tree: &PointTree, radius: f32, max_nn: usize) -> Vec<Vec<u32>> {
    points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            // One more than asked, for the point itself.
            let mut nn = tree.hybrid(p, radius, max_nn + 1);
            if let Some(pos) = nn.iter().position(|&j| j as usize == i) {
                nn.remove(pos);
            }
            nn.truncate(max_nn);
            nn
        })
        .collect()
}

/// Unit normals by PCA: the eigenvector of the smallest eigenvalue of the covariance of each
/// point with its (at most `max_nn` nearest, within `radius`) neighbours, oriented towards the
/// origin (the sensor of a scan). A point with fewer than two neighbours, or a degenerate
/// neighbourhood, gets the normal (0, 0, 1).
pub fn normals(points: &[Point], tree: &PointTree, radius: f32, max_nn: usize) -> Vec<Point> {
    points
        .iter()
        .map(|p| {
            let nn = tree.hybrid(p, radius, max_nn);
            if nn.len() < 3 {
                return [0.0, 0.0, 1.0];
            }
            let mut mean = Vector3::<f64>::zeros();
            for &j in &nn {
                mean += vec3(&points[j as usize]);
            }
            mean /= nn.len() as f64;
            let mut cov = Matrix3::<f64>::zeros();
            for &j in &nn {
                let d = vec3(&points[j as usize]) - mean;
                cov += d * d.transpose();
            }
            let eig = SymmetricEigen::new(cov);
            let k = eig.eigenvalues.imin();
            let mut n = eig.eigenvectors.column(k).into_owned();
            let norm = n.norm();
            if !(norm > 0.0 && norm.is_finite()) {
                return [0.0, 0.0, 1.0];
            }
            n /= norm;
            if n.dot(&vec3(p)) > 0.0 {
                n = -n;
            }
            [n.x as f32, n.y as f32, n.z as f32]
        })
        .collect()
}

fn vec3(p: &Point) -> Vector3<f64> {
    Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
}

/// The pair features (α, φ, θ) of the module doc, or `None` for a pair without a frame.
pub fn pair_features(ps: &Point, ns: &Point, pt: &Point, nt: &Point) -> Option<[f64; 3]> {
    let (ps, ns, pt, nt) = (vec3(ps), vec3(ns), vec3(pt), vec3(nt));
    let delta = pt - ps;
    let dist = delta.norm();
    if dist == 0.0 {
        return None;
    }
    let mut d = delta / dist;
    let (mut u, mut nt) = (ns, nt);
    // Source: the point whose normal is closer to the joining line.
    if nt.dot(&d).abs().acos() < u.dot(&d).abs().acos() {
        std::mem::swap(&mut u, &mut nt);
        d = -d;
    }
    let v = u.cross(&d);
    let vn = v.norm();
    if vn < 1e-12 {
        return None;
    }
    let v = v / vn;
    let w = u.cross(&v);
    Some([v.dot(&nt), u.dot(&d), w.dot(&nt).atan2(u.dot(&nt))])
}

/// The bin of `x` in `[lo, hi]` split into [`BINS`] equal bins (the top edge in the last bin).
pub fn bin(x: f64, lo: f64, hi: f64) -> usize {
    let b = ((x - lo) / (hi - lo) * BINS as f64).floor();
    if b.is_nan() || b < 0.0 {
        0
    } else {
        (b as usize).min(BINS - 1)
    }
}

/// SPFH of every point from its neighbour lists.
pub fn spfh(points: &[Point], normals: &[Point], neighbours: &[Vec<u32>]) -> Vec<Feature> {
    use std::f64::consts::PI;
    points
        .iter()
        .zip(normals)
        .zip(neighbours)
        .map(|((p, n), nn)| {
            let mut h = [0.0f64; DIM];
            let mut pairs = 0usize;
            for &j in nn {
                let j = j as usize;
                if let Some([a, f, t]) = pair_features(p, n, &points[j], &normals[j]) {
                    h[bin(a, -1.0, 1.0)] += 1.0;
                    h[BINS + bin(f, -1.0, 1.0)] += 1.0;
                    h[2 * BINS + bin(t, -PI, PI)] += 1.0;
                    pairs += 1;
                }
            }
            let mut out = [0.0f32; DIM];
            if pairs > 0 {
                let scale = 100.0 / pairs as f64;
                for (o, v) in out.iter_mut().zip(h) {
                    *o = (v * scale) as f32;
                }
            }
            out
        })
        .collect()
}

/// FPFH of every point: neighbours within `radius` (at most `max_nn`), the module doc's formula.
pub fn fpfh(points: &[Point], normals: &[Point], radius: f32, max_nn: usize) -> Vec<Feature> {
    let tree = PointTree::new(points);
    let nn = neighbours(points, &tree, radius, max_nn);
    let s = spfh(points, normals, &nn);
    points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let mut acc = [0.0f64; DIM];
            let k = nn[i].len();
            for &j in &nn[i] {
                let j = j as usize;
                let w = vec3(p).metric_distance(&vec3(&points[j]));
                if w > 0.0 {
                    for (a, &v) in acc.iter_mut().zip(&s[j]) {
                        *a += v as f64 / w;
                    }
                }
            }
            let mut out = s[i];
            if k > 0 {
                for (o, a) in out.iter_mut().zip(acc) {
                    *o = (*o as f64 + a / k as f64) as f32;
                }
            }
            out
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    /// A small curved patch with a few features (no two points at the same position).
    fn patch() -> Vec<Point> {
        let mut pts = Vec::new();
        for i in 0..12 {
            for j in 0..12 {
                let x = i as f32 * 0.1 + 0.013 * (j as f32 * 1.7).sin();
                let y = j as f32 * 0.1 + 0.011 * (i as f32 * 2.3).cos();
                let z = 0.3 * (x * 2.0).sin() * (y * 1.5).cos() + 0.05 * (x * y * 9.0).sin();
                pts.push([x, y, z]);
            }
        }
        pts
    }

    #[test]
    fn pair_features_match_hand_computed_values() {
        // p_s at 0 with n_s = z, p_t at x with n_t tilted by 45° towards x in the xz plane.
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let f = pair_features(
            &[0.0; 3],
            &[0.0, 0.0, 1.0],
            &[1.0, 0.0, 0.0],
            &[s as f32, 0.0, s as f32],
        )
        .unwrap();
        // n_t · d = s, n_s · d = 0: n_t is closer to the line, so the pair is swapped:
        // u = n_t, d = −x, computed by hand:
        // v = u × (−x) = (s,0,s) × (−1,0,0) = (0·0 − s·0, s·(−1) − s·0, s·0 − 0·(−1)) = (0, −s, 0),
        // normalised v = (0, −1, 0); w = u × v = (s,0,s) × (0,−1,0) = (s, 0, −s).
        // α = v · n_s = 0, φ = u · d = −s, θ = atan2(w · n_s, u · n_s) = atan2(−s, s) = −π/4.
        assert!((f[0] - 0.0).abs() < 1e-6, "{f:?}");
        assert!((f[1] + s).abs() < 1e-6, "{f:?}");
        assert!((f[2] + PI / 4.0).abs() < 1e-6, "{f:?}");
        // Parallel normals on a plane: α = 0, φ = 0, θ = 0.
        let g = pair_features(
            &[0.0; 3],
            &[0.0, 0.0, 1.0],
            &[0.0, 2.0, 0.0],
            &[0.0, 0.0, 1.0],
        )
        .unwrap();
        assert!(g.iter().all(|v| v.abs() < 1e-9), "{g:?}");
        // n_t turned about d by 90°: n_s = z, n_t = y, d = x (both normals ⟂ d, no swap).
        // v = z × x = y, w = z × y = −x; α = v · n_t = 1, φ = 0, θ = atan2(−x · y, z · y) = 0.
        let h = pair_features(
            &[0.0; 3],
            &[0.0, 0.0, 1.0],
            &[3.0, 0.0, 0.0],
            &[0.0, 1.0, 0.0],
        )
        .unwrap();
        assert!(
            (h[0] - 1.0).abs() < 1e-9 && h[1].abs() < 1e-9 && h[2].abs() < 1e-9,
            "{h:?}"
        );
        // A θ off zero without a swap: n_s = (s, 0, s) (45° to d = x), n_t = (½, 0, −√3/2)
        // (60° to d, farther). v = u × x = (0, s, 0) → (0, 1, 0), w = u × v = (−s, 0, s);
        // α = 0, φ = s, θ = atan2(w · n_t, u · n_t) = atan2(−(1 + √3)s/2, (1 − √3)s/2) = −7π/12
        // (n_t lies 105° from u, on the −w side).
        let r3 = 3f64.sqrt();
        let m = pair_features(
            &[0.0; 3],
            &[s as f32, 0.0, s as f32],
            &[1.0, 0.0, 0.0],
            &[0.5, 0.0, (-r3 / 2.0) as f32],
        )
        .unwrap();
        assert!(m[0].abs() < 1e-6 && (m[1] - s).abs() < 1e-6, "{m:?}");
        assert!((m[2] + 7.0 * PI / 12.0).abs() < 1e-6, "{m:?}");
        // Coincident points have no frame.
        assert!(pair_features(&[1.0; 3], &[0.0, 0.0, 1.0], &[1.0; 3], &[0.0, 0.0, 1.0]).is_none());
        // n_s ∥ d and n_t ∥ d: no frame.
        assert!(
            pair_features(
                &[0.0; 3],
                &[1.0, 0.0, 0.0],
                &[1.0, 0.0, 0.0],
                &[1.0, 0.0, 0.0]
            )
            .is_none()
        );
    }

    #[test]
    fn bins_cover_the_ranges() {
        assert_eq!(bin(-1.0, -1.0, 1.0), 0);
        assert_eq!(bin(1.0, -1.0, 1.0), BINS - 1);
        assert_eq!(bin(0.0, -1.0, 1.0), 5);
        assert_eq!(bin(-PI, -PI, PI), 0);
        assert_eq!(bin(PI, -PI, PI), BINS - 1);
        assert_eq!(bin(-1.0 + 2.0 / 11.0 + 1e-9, -1.0, 1.0), 1);
    }

    /// FPFH from the published definition, every step by brute force: neighbours by scanning
    /// all points, histograms by counting, the weighted sum written out.
    #[test]
    fn fpfh_matches_a_brute_force_computation_of_the_definition() {
        let pts = patch();
        let tree = PointTree::new(&pts);
        let nrm = normals(&pts, &tree, 0.25, 30);
        let (radius, max_nn) = (0.35f32, 12usize);
        let got = fpfh(&pts, &nrm, radius, max_nn);

        let d = |a: &Point, b: &Point| {
            ((a[0] - b[0]) as f64)
                .hypot((a[1] - b[1]) as f64)
                .hypot((a[2] - b[2]) as f64)
        };
        let brute_nn: Vec<Vec<usize>> = (0..pts.len())
            .map(|i| {
                let mut c: Vec<usize> = (0..pts.len())
                    .filter(|&j| j != i && d(&pts[i], &pts[j]) < radius as f64)
                    .collect();
                c.sort_by(|&a, &b| d(&pts[i], &pts[a]).total_cmp(&d(&pts[i], &pts[b])));
                c.truncate(max_nn);
                c
            })
            .collect();
        let brute_spfh: Vec<Vec<f64>> = (0..pts.len())
            .map(|i| {
                let mut h = vec![0.0; 33];
                let mut n = 0.0;
                for &j in &brute_nn[i] {
                    if let Some(f) = pair_features(&pts[i], &nrm[i], &pts[j], &nrm[j]) {
                        let ranges = [(-1.0, 1.0), (-1.0, 1.0), (-PI, PI)];
                        for a in 0..3 {
                            let (lo, hi) = ranges[a];
                            let mut b = 0;
                            while b + 1 < 11 && f[a] >= lo + (b + 1) as f64 * (hi - lo) / 11.0 {
                                b += 1;
                            }
                            h[11 * a + b] += 1.0;
                        }
                        n += 1.0;
                    }
                }
                if n > 0.0 {
                    h.iter_mut().for_each(|v| *v *= 100.0 / n);
                }
                h
            })
            .collect();
        let mut nonzero_blocks = 0;
        for i in 0..pts.len() {
            let k = brute_nn[i].len() as f64;
            for b in 0..33 {
                let mut want = brute_spfh[i][b];
                if k > 0.0 {
                    let s: f64 = brute_nn[i]
                        .iter()
                        .map(|&j| brute_spfh[j][b] / d(&pts[i], &pts[j]))
                        .sum();
                    want += s / k;
                }
                let g = got[i][b] as f64;
                assert!(
                    (g - want).abs() <= 1e-3 * want.abs().max(1.0),
                    "point {i} bin {b}: {g} vs {want}"
                );
                if want > 0.0 {
                    nonzero_blocks += 1;
                }
            }
        }
        assert!(
            nonzero_blocks > 3 * pts.len(),
            "the test cloud must fill histograms"
        );
    }

    #[test]
    fn normals_are_unit_and_fit_a_plane() {
        // Points on the plane z = 0.5 x + 1 (normal ∝ (−0.5, 0, 1)), oriented towards the origin.
        let mut pts = Vec::new();
        for i in 0..10 {
            for j in 0..10 {
                let (x, y) = (i as f32 * 0.1 + 0.01 * j as f32, j as f32 * 0.1);
                pts.push([x, y, 0.5 * x + 1.0]);
            }
        }
        let tree = PointTree::new(&pts);
        let want = Vector3::new(-0.5f64, 0.0, 1.0).normalize();
        for (p, n) in pts.iter().zip(normals(&pts, &tree, 0.25, 30)) {
            let n = vec3(&n);
            assert!((n.norm() - 1.0).abs() < 1e-5);
            assert!(n.dot(&want).abs() > 1.0 - 1e-5);
            assert!(n.dot(&vec3(p)) <= 0.0, "towards the origin");
        }
    }

    #[test]
    fn fpfh_is_invariant_under_rigid_motion() {
        let pts = patch();
        let tree = PointTree::new(&pts);
        let nrm = normals(&pts, &tree, 0.25, 30);
        let a = fpfh(&pts, &nrm, 0.35, 20);
        let t = crate::geometry::axis_angle([0.3, -0.5, 0.8], 1.1, [0.4, -0.2, 0.1]);
        let rot = |p: &Point| {
            let q = crate::geometry::apply(&t, [p[0] as f64, p[1] as f64, p[2] as f64]);
            let o = crate::geometry::apply(&t, [0.0; 3]);
            [
                (q[0] - o[0]) as f32,
                (q[1] - o[1]) as f32,
                (q[2] - o[2]) as f32,
            ]
        };
        let moved: Vec<Point> = pts
            .iter()
            .map(|p| crate::geometry::apply_f32(&t, *p))
            .collect();
        let moved_n: Vec<Point> = nrm.iter().map(rot).collect();
        let b = fpfh(&moved, &moved_n, 0.35, 20);
        let mut close = 0usize;
        for (x, y) in a.iter().zip(&b) {
            let diff: f32 = x.iter().zip(y).map(|(u, v)| (u - v).abs()).sum();
            let size: f32 = x.iter().sum();
            if diff <= 1e-3 * size {
                close += 1;
            }
        }
        // Bin edges may flip a pair or two under f32 rounding; nearly all descriptors agree.
        assert!(close * 100 >= a.len() * 95, "{close} of {}", a.len());
    }
}
