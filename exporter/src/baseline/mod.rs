//! The classical baseline of `speal baseline`: FPFH features + RANSAC (+ point-to-plane ICP),
//! with the parameters of Open3D's global registration tutorial for a voxel size v:
//!
//! 1. voxel-downsample both clouds at v (voxel centroids, core's grid subsampling);
//! 2. normals by PCA within 2v (at most 30 neighbours), oriented towards the origin;
//! 3. FPFH ([`fpfh`]) within 5v (at most 100 neighbours);
//! 4. correspondences: every source point with its nearest reference point in feature space
//!    (no mutual filter);
//! 5. RANSAC ([`ransac`]): 3-point samples, distance threshold 1.5v, edge-length checker 0.9,
//!    at most 100 000 samples, confidence 0.999;
//! 6. optionally point-to-plane ICP ([`icp`]) with threshold 0.4v (30 iterations) on the
//!    downsampled clouds.
//!
//! Deterministic for a seed. The inlier ratio of a pair ([`Outcome::inlier_ratio`]) is the
//! fraction of the step-4 correspondences whose points lie within a radius of each other under
//! the ground truth (by default 2v: 0.1 m for 3DMatch, as its feature-match recall, and 0.6 m
//! for KITTI at v = 0.3 m).

pub mod fpfh;
pub mod icp;
pub mod ransac;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use speal_core::input::Point;
use speal_core::pyramid::grid;

use crate::geometry::{self, Matrix4};
pub use fpfh::Feature;
pub use ransac::RansacParams;

/// Default voxel size of a dataset setting: 0.05 m for `3dmatch`, 0.3 m for `kitti`,
/// `kitti-cs` and `forest` (and any other or unknown setting).
pub fn default_voxel(setting: Option<&str>) -> f32 {
    match setting {
        Some(s) if s.eq_ignore_ascii_case("3dmatch") || s.eq_ignore_ascii_case("3dlomatch") => 0.05,
        _ => 0.3,
    }
}

/// Baseline parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Params {
    /// Voxel size v (metres).
    pub voxel: f32,
    /// Run point-to-plane ICP after RANSAC.
    pub icp: bool,
    /// RANSAC's sample cap.
    pub max_iterations: u32,
    /// RANSAC's confidence.
    pub confidence: f64,
    /// RANSAC's seed.
    pub seed: u64,
}

impl Params {
    /// The tutorial's parameters for voxel size `voxel`.
    pub fn new(voxel: f32) -> Self {
        Params {
            voxel,
            icp: false,
            max_iterations: 100_000,
            confidence: 0.999,
            seed: 0,
        }
    }
}

/// Why the baseline could not run on a pair.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum BaselineError {
    /// The voxel size is not a positive finite length.
    #[error("voxel size {0} is not a positive length (pass --voxel in metres)")]
    BadVoxel(f32),
    /// A cloud has a non-finite coordinate.
    #[error("the {0} cloud has a NaN or infinite coordinate")]
    NonFinite(&'static str),
    /// A cloud has fewer than 3 points after downsampling.
    #[error(
        "the {which} cloud has {points} point(s) after downsampling at {voxel} m (3 needed; try a smaller --voxel)"
    )]
    TooFewPoints {
        /// `reference` or `source`.
        which: &'static str,
        /// Points left.
        points: usize,
        /// The voxel size.
        voxel: f32,
    },
}

/// A registered pair.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    /// The estimate mapping src into ref.
    pub transform: Matrix4,
    /// RANSAC's inlier count (before ICP).
    pub inliers: u32,
    /// RANSAC samples drawn.
    pub iterations: u32,
    /// Downsampled reference cloud.
    pub ref_points: Vec<Point>,
    /// Downsampled source cloud.
    pub src_points: Vec<Point>,
    /// Feature correspondences (source index, reference index) into the downsampled clouds.
    pub matches: Vec<(u32, u32)>,
}

impl Outcome {
    /// Fraction of [`Outcome::matches`] within `radius` under `gt` (src into ref); `None`
    /// without matches.
    pub fn inlier_ratio(&self, gt: &Matrix4, radius: f64) -> Option<f64> {
        if self.matches.is_empty() {
            return None;
        }
        let good = self
            .matches
            .iter()
            .filter(|&&(s, r)| {
                let p = geometry::apply_f32(gt, self.src_points[s as usize]);
                let q = self.ref_points[r as usize];
                let d2: f64 = (0..3).map(|a| ((p[a] - q[a]) as f64).powi(2)).sum();
                d2 < radius * radius
            })
            .count();
        Some(good as f64 / self.matches.len() as f64)
    }
}

/// Voxel centroids of `points` at voxel size `voxel` (core's grid subsampling).
pub fn downsample(points: &[Point], voxel: f32) -> Result<Vec<Point>, BaselineError> {
    let mut scratch = vec![0u64; points.len()];
    let voxels =
        grid::voxelize(points, voxel, &mut scratch).map_err(|_| BaselineError::BadVoxel(voxel))?;
    let mut out = vec![[0.0f32; 3]; voxels.len()];
    let n = voxels.write_centroids(&mut out);
    out.truncate(n);
    Ok(out)
}

/// A downsampled cloud with its normals and FPFH descriptors.
#[derive(Debug, Clone, PartialEq)]
pub struct Described {
    /// Voxel centroids.
    pub points: Vec<Point>,
    /// Their unit normals.
    pub normals: Vec<Point>,
    /// Their descriptors.
    pub features: Vec<Feature>,
}

/// Downsampled points, their normals and FPFH descriptors at voxel size `voxel`.
pub fn describe(
    points: &[Point],
    voxel: f32,
    which: &'static str,
) -> Result<Described, BaselineError> {
    if points.iter().flatten().any(|c| !c.is_finite()) {
        return Err(BaselineError::NonFinite(which));
    }
    let down = downsample(points, voxel)?;
    if down.len() < 3 {
        return Err(BaselineError::TooFewPoints {
            which,
            points: down.len(),
            voxel,
        });
    }
    let tree = fpfh::PointTree::new(&down);
    let normals = fpfh::normals(&down, &tree, 2.0 * voxel, 30);
    let features = fpfh::fpfh(&down, &normals, 5.0 * voxel, 100);
    Ok(Described {
        points: down,
        normals,
        features,
    })
}

/// Nearest reference descriptor of every source descriptor: (source index, reference index).
pub fn match_features(src: &[Feature], reference: &[Feature]) -> Vec<(u32, u32)> {
    if reference.is_empty() {
        return Vec::new();
    }
    let tree: ImmutableKdTree<f32, { fpfh::DIM }> = ImmutableKdTree::new_from_slice(reference);
    src.iter()
        .enumerate()
        .map(|(i, f)| {
            (
                i as u32,
                tree.nearest_one::<SquaredEuclidean>(f).item as u32,
            )
        })
        .collect()
}

/// Registers `src` to `reference` (the module doc's pipeline).
pub fn register(reference: &[Point], src: &[Point], p: &Params) -> Result<Outcome, BaselineError> {
    let v = p.voxel;
    if !(v > 0.0 && v.is_finite()) {
        return Err(BaselineError::BadVoxel(v));
    }
    let Described {
        points: ref_points,
        normals: ref_normals,
        features: ref_f,
    } = describe(reference, v, "reference")?;
    let Described {
        points: src_points,
        features: src_f,
        ..
    } = describe(src, v, "source")?;
    let matches = match_features(&src_f, &ref_f);
    let pairs: Vec<(Point, Point)> = matches
        .iter()
        .map(|&(s, r)| (src_points[s as usize], ref_points[r as usize]))
        .collect();
    let rp = RansacParams {
        distance: 1.5 * v,
        edge_ratio: 0.9,
        max_iterations: p.max_iterations,
        confidence: p.confidence,
        seed: p.seed,
    };
    let (mut transform, inliers, iterations) = match ransac::ransac(&pairs, &rp) {
        Some(r) => (geometry::from_f32(&r.transform), r.inliers, r.iterations),
        None => (geometry::IDENTITY, 0, 0),
    };
    if p.icp {
        transform = icp::point_to_plane(
            &src_points,
            &ref_points,
            &ref_normals,
            &transform,
            0.4 * v,
            30,
        )
        .transform;
    }
    Ok(Outcome {
        transform,
        inliers,
        iterations,
        ref_points,
        src_points,
        matches,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{apply_f32, axis_angle, inverse, rre_deg, rte_m};

    /// A room corner with a box and a bump: enough structure for FPFH.
    fn scene() -> Vec<Point> {
        let mut pts = Vec::new();
        let s = 0.025f32;
        for i in 0..80 {
            for j in 0..80 {
                let (a, b) = (i as f32 * s, j as f32 * s);
                pts.push([a, b, 0.0]);
                pts.push([a, 0.0, b]);
                pts.push([0.0, a, b]);
                let bump = 0.3 * (-((a - 1.2).powi(2) + (b - 0.8).powi(2)) * 8.0).exp();
                pts.push([a, b, bump + 1e-3]);
            }
        }
        for i in 0..20 {
            for j in 0..20 {
                let (a, b) = (0.4 + i as f32 * s, 0.3 + j as f32 * s);
                pts.push([a, b, 0.5]);
                pts.push([a, 0.3, 0.5 * j as f32 / 20.0]);
                pts.push([0.4, b, 0.5 * i as f32 / 20.0]);
            }
        }
        pts
    }

    #[test]
    fn registers_a_synthetic_scene_and_reports_its_inlier_ratio() {
        let reference = scene();
        let gt = axis_angle([0.2, 0.4, 1.0], 0.6, [0.3, -0.2, 0.1]);
        let inv = inverse(&gt);
        let src: Vec<Point> = reference.iter().map(|p| apply_f32(&inv, *p)).collect();
        let mut p = Params::new(0.05);
        p.seed = 3;
        let out = register(&reference, &src, &p).unwrap();
        assert!(
            rre_deg(&out.transform, &gt) < 3.0,
            "{}",
            rre_deg(&out.transform, &gt)
        );
        assert!(
            rte_m(&out.transform, &gt) < 0.1,
            "{}",
            rte_m(&out.transform, &gt)
        );
        let ir = out.inlier_ratio(&gt, 0.1).unwrap();
        assert!(ir > 0.0 && ir <= 1.0);
        // Under a transform far from the truth almost nothing is an inlier.
        let far = axis_angle([1.0, 0.0, 0.0], 2.0, [5.0, 0.0, 0.0]);
        assert!(out.inlier_ratio(&far, 0.1).unwrap() < ir);
        p.icp = true;
        let refined = register(&reference, &src, &p).unwrap();
        assert!(rre_deg(&refined.transform, &gt) < 1.0);
        assert!(rte_m(&refined.transform, &gt) < 0.02);
    }

    #[test]
    fn bad_input_gets_typed_errors() {
        let p = Params::new(0.05);
        let good = scene();
        assert_eq!(
            register(&good, &[[0.0; 3], [1.0; 3]], &p).unwrap_err(),
            BaselineError::TooFewPoints {
                which: "source",
                points: 2,
                voxel: 0.05
            }
        );
        let mut nan = good.clone();
        nan[5][1] = f32::NAN;
        assert_eq!(
            register(&nan, &good, &p).unwrap_err(),
            BaselineError::NonFinite("reference")
        );
        assert_eq!(
            register(&good, &good, &Params::new(0.0)).unwrap_err(),
            BaselineError::BadVoxel(0.0)
        );
        let msg = register(&good, &good, &Params::new(f32::NAN))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("--voxel"), "{msg}");
    }
}
