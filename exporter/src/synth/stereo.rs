//! A stereo-reconstruction-like cloud (the `kitti-cs` setting's second source, standing in for
//! KITTI CrossSource's clouds reconstructed from the stereo images): a depth image over the
//! forward camera's frustum (KITTI's rectified colour camera: 1242 × 375 pixels, focal length
//! about 721 px, stereo baseline 0.54 m, mounted 1.65 m above the road), with
//! - depth noise of a disparity error `σ_d`: `σ_z = z² σ_d / (f b)`, growing with the square
//!   of the depth;
//! - edge bleeding: at a depth discontinuity, pixels take depths between the two sides
//!   ("flying pixels" of stereo matching);
//! - outliers: a fraction of the pixels with a random depth;
//! - a global scale error (reconstructions are only known up to a drift in scale), uniform in
//!   `1 ± scale_error`.
//!
//! The image is simulated at a coarser pixel pitch (`stride` full-resolution pixels); the
//! noise is computed in full-resolution pixels.

use nalgebra::Isometry3;
use rand::Rng;

use super::noise::gaussian;
use super::raycast::{Scene, V3, mix64};

/// Parameters of the stereo reconstruction.
#[derive(Debug, Clone)]
pub struct StereoCamera {
    /// Image width, full-resolution pixels.
    pub width: usize,
    /// Image height, full-resolution pixels.
    pub height: usize,
    /// Focal length, full-resolution pixels.
    pub focal: f64,
    /// Stereo baseline, metres.
    pub baseline: f64,
    /// Disparity error (1σ), full-resolution pixels.
    pub disparity_sigma: f64,
    /// Simulate one pixel in `stride × stride`.
    pub stride: usize,
    /// Depths beyond this are discarded, metres.
    pub max_depth: f64,
    /// Depths below this are discarded, metres.
    pub min_depth: f64,
    /// Probability that a pixel at a depth discontinuity bleeds.
    pub bleed: f64,
    /// Relative depth jump that counts as a discontinuity.
    pub edge_jump: f64,
    /// Fraction of pixels replaced by outliers.
    pub outliers: f64,
    /// Largest relative scale error.
    pub scale_error: f64,
}

impl StereoCamera {
    /// The KITTI-like default of the `kitti-cs` setting.
    pub fn kitti() -> Self {
        StereoCamera {
            width: 1242,
            height: 375,
            focal: 721.5,
            baseline: 0.54,
            disparity_sigma: 0.25,
            stride: 3,
            max_depth: 35.0,
            min_depth: 1.5,
            bleed: 0.5,
            edge_jump: 0.1,
            outliers: 0.01,
            scale_error: 0.05,
        }
    }

    /// The reconstruction from `pose` (camera body frame → world; x forward, y left, z up);
    /// the points in the camera body frame, and the scale factor that was applied.
    pub fn reconstruct(
        &self,
        scene: &Scene,
        pose: &Isometry3<f64>,
        rng: &mut impl Rng,
        key: u64,
    ) -> (Vec<[f64; 3]>, f64) {
        let (cols, rows) = (self.width / self.stride, self.height / self.stride);
        let (cx, cy) = (self.width as f64 / 2.0, self.height as f64 / 2.0);
        let origin = pose.translation.vector;
        // Depth image (forward distance); 0 = no return.
        let ray = |u: usize, v: usize| {
            let px = (u * self.stride) as f64 + self.stride as f64 / 2.0;
            let py = (v * self.stride) as f64 + self.stride as f64 / 2.0;
            V3::new(1.0, -(px - cx) / self.focal, -(py - cy) / self.focal)
        };
        let mut depth = vec![0.0f64; cols * rows];
        for v in 0..rows {
            for u in 0..cols {
                let local = ray(u, v);
                let n = local.norm();
                let dir = pose.rotation * (local / n);
                let t_max = self.max_depth * 1.2 * n;
                if let Some(t) =
                    scene.cast(&origin, &dir, t_max, mix64(key ^ (v * cols + u) as u64))
                {
                    depth[v * cols + u] = t / n;
                }
            }
        }
        let mut out_depth = depth.clone();
        for v in 0..rows {
            for u in 0..cols {
                let z = depth[v * cols + u];
                let right = if u + 1 < cols {
                    depth[v * cols + u + 1]
                } else {
                    0.0
                };
                let below = if v + 1 < rows {
                    depth[(v + 1) * cols + u]
                } else {
                    0.0
                };
                let draw: f64 = rng.random();
                let mix: f64 = rng.random();
                if z <= 0.0 {
                    continue;
                }
                for nb in [right, below] {
                    if nb > 0.0 && (nb - z).abs() > self.edge_jump * z.min(nb) && draw < self.bleed
                    {
                        out_depth[v * cols + u] = z + mix * (nb - z);
                        break;
                    }
                }
            }
        }
        let scale = 1.0 + rng.random_range(-self.scale_error..=self.scale_error);
        let sigma_scale = self.disparity_sigma / (self.focal * self.baseline);
        let mut out = Vec::with_capacity(cols * rows);
        for v in 0..rows {
            for u in 0..cols {
                let noise = gaussian(rng);
                let outlier: f64 = rng.random();
                let outlier_depth = rng.random_range(self.min_depth..self.max_depth);
                let mut z = out_depth[v * cols + u];
                if z <= 0.0 {
                    continue;
                }
                if outlier < self.outliers {
                    z = outlier_depth;
                } else {
                    z += noise * sigma_scale * z * z;
                }
                if z < self.min_depth || z > self.max_depth {
                    continue;
                }
                out.push((ray(u, v) * z * scale).into());
            }
        }
        (out, scale)
    }
}
