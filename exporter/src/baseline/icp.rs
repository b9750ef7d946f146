//! Point-to-plane ICP (Chen & Medioni), as Open3D's `registration_icp` with
//! `TransformationEstimationPointToPlane`: each source point is paired with its nearest reference
//! point within `threshold`, and the linearised problem
//! min Σ ((R p + t − q) · n_q)² is solved for a small rotation ω and translation t, up to
//! `max_iterations` times or until the update is negligible.

use nalgebra::{Matrix6, Rotation3, Vector3, Vector6};
use speal_core::input::Point;

use super::fpfh::PointTree;
use crate::geometry::{Matrix4, apply_f32, compose};

/// The outcome of [`point_to_plane`].
#[derive(Debug, Clone, PartialEq)]
pub struct IcpResult {
    /// The refined transform mapping src into ref.
    pub transform: Matrix4,
    /// Source points with a reference point within the threshold under it.
    pub inliers: u32,
    /// Iterations run.
    pub iterations: u32,
}

/// Refines `init` (src into ref) by point-to-plane ICP against `reference` with its unit
/// `normals`.
pub fn point_to_plane(
    src: &[Point],
    reference: &[Point],
    normals: &[Point],
    init: &Matrix4,
    threshold: f32,
    max_iterations: u32,
) -> IcpResult {
    let tree = PointTree::new(reference);
    let mut t = *init;
    let bound = threshold * threshold;
    let pairs = |t: &Matrix4| {
        src.iter()
            .filter_map(|s| {
                let p = apply_f32(t, *s);
                let (j, d2) = tree.nearest(&p)?;
                (d2 < bound).then_some((p, j as usize))
            })
            .collect::<Vec<_>>()
    };
    let mut iterations = 0;
    for _ in 0..max_iterations {
        let found = pairs(&t);
        if found.len() < 6 {
            break;
        }
        iterations += 1;
        let mut a = Matrix6::<f64>::zeros();
        let mut b = Vector6::<f64>::zeros();
        for (p, j) in &found {
            let p = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            let q = reference[*j];
            let q = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
            let n = normals[*j];
            let n = Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64);
            let c = p.cross(&n);
            let jrow = Vector6::new(c.x, c.y, c.z, n.x, n.y, n.z);
            let r = (p - q).dot(&n);
            a += jrow * jrow.transpose();
            b -= jrow * r;
        }
        let Some(x) = a.cholesky().map(|c| c.solve(&b)) else {
            break;
        };
        let w = Vector3::new(x[0], x[1], x[2]);
        let rot = Rotation3::new(w);
        let mut step = crate::geometry::IDENTITY;
        for r in 0..3 {
            for c in 0..3 {
                step[r][c] = rot[(r, c)];
            }
            step[r][3] = x[3 + r];
        }
        t = compose(&step, &t);
        if x.norm() < 1e-7 {
            break;
        }
    }
    let inliers = pairs(&t).len() as u32;
    IcpResult {
        transform: t,
        inliers,
        iterations,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::baseline::fpfh::normals;
    use crate::geometry::{axis_angle, inverse, rre_deg, rte_m};

    #[test]
    fn icp_refines_a_nearby_estimate_on_a_curved_surface() {
        let mut reference = Vec::new();
        for i in 0..40 {
            for j in 0..40 {
                let (x, y) = (i as f32 * 0.05, j as f32 * 0.05);
                reference.push([x, y, 0.3 * (3.0 * x).sin() + 0.2 * (2.0 * y).cos() + 2.0]);
            }
        }
        let tree = PointTree::new(&reference);
        let nrm = normals(&reference, &tree, 0.12, 30);
        let gt = axis_angle([0.1, 0.3, 1.0], 0.05, [0.02, -0.03, 0.01]);
        // src = gt⁻¹ ref, so gt maps src onto ref.
        let inv = inverse(&gt);
        let src: Vec<Point> = reference.iter().map(|p| apply_f32(&inv, *p)).collect();
        let start = axis_angle([0.0, 0.0, 1.0], 0.0, [0.0; 3]);
        let before = (rre_deg(&start, &gt), rte_m(&start, &gt));
        let res = point_to_plane(&src, &reference, &nrm, &start, 0.2, 30);
        let after = (rre_deg(&res.transform, &gt), rte_m(&res.transform, &gt));
        assert!(after.0 < 0.05 && after.1 < 0.005, "{before:?} -> {after:?}");
        assert_eq!(res.inliers as usize, src.len());
    }
}
