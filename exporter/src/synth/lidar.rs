//! A spinning multi-beam LiDAR after the Velodyne HDL-64E data sheet: 64 lasers over a
//! vertical field of view of +2° to −24.9° (upper block of 32 lasers from +2° to −8.33° at
//! about 1/3°, lower block of 32 from −8.83° to −24.9° at about 1/2°), range accuracy below
//! 2 cm (1σ), range up to 120 m (50 m for dark targets), mounted 1.73 m above the road as on
//! the KITTI recording car.
//!
//! The data sheet's azimuth step is 0.08° at 10 Hz (4500 columns); the default here is 0.24°
//! (1500 columns), which after the 0.3 m voxel filter thins the far field only and keeps a
//! scan near 10⁵ rays and 8k–20k voxels. The largest range is 90 m (KITTI scans rarely
//! return beyond that), with dropouts growing with the square of the range.

use nalgebra::Isometry3;
use rand::Rng;

use super::noise::gaussian;
use super::raycast::{Scene, V3, mix64};

/// Parameters of a spinning LiDAR.
#[derive(Debug, Clone)]
pub struct SpinningLidar {
    /// Elevation of each laser, degrees.
    pub elevations_deg: Vec<f64>,
    /// Azimuth steps per revolution.
    pub columns: usize,
    /// Largest range, metres.
    pub max_range: f64,
    /// Returns closer than this are removed (the recording car itself), metres.
    pub min_range: f64,
    /// Range noise (1σ), metres.
    pub range_sigma: f64,
    /// Probability that a return is lost at zero range.
    pub dropout: f64,
    /// Extra loss probability at the largest range (quadratic in range).
    pub far_dropout: f64,
}

impl SpinningLidar {
    /// The HDL-64E-like default of the `kitti` setting.
    pub fn hdl64e() -> Self {
        let upper = (0..32).map(|i| 2.0 - i as f64 * (2.0 + 8.33) / 31.0);
        let lower = (0..32).map(|i| -8.83 - i as f64 * (24.9 - 8.83) / 31.0);
        SpinningLidar {
            elevations_deg: upper.chain(lower).collect(),
            columns: 1500,
            max_range: 90.0,
            min_range: 2.5,
            range_sigma: 0.02,
            dropout: 0.05,
            far_dropout: 0.25,
        }
    }

    /// One revolution from `pose` (sensor → world); the returns in the sensor frame.
    pub fn scan(
        &self,
        scene: &Scene,
        pose: &Isometry3<f64>,
        rng: &mut impl Rng,
        key: u64,
    ) -> Vec<[f64; 3]> {
        let mut out = Vec::with_capacity(self.columns * self.elevations_deg.len());
        let origin = pose.translation.vector;
        let start: f64 = rng.random_range(0.0..std::f64::consts::TAU);
        for c in 0..self.columns {
            let az = start + c as f64 * std::f64::consts::TAU / self.columns as f64;
            let (sa, ca) = az.sin_cos();
            for (l, el) in self.elevations_deg.iter().enumerate() {
                let (se, ce) = el.to_radians().sin_cos();
                let local = V3::new(ce * ca, ce * sa, se);
                let dir = pose.rotation * local;
                let ray_key = mix64(key ^ ((c as u64) << 8 | l as u64));
                let hit = scene.cast(&origin, &dir, self.max_range, ray_key);
                let noise = gaussian(rng) * self.range_sigma;
                let drop: f64 = rng.random();
                let Some(t) = hit else { continue };
                let r = t + noise;
                let lost = self.dropout + self.far_dropout * (t / self.max_range).powi(2);
                if r < self.min_range || r > self.max_range || drop < lost {
                    continue;
                }
                out.push((local * r).into());
            }
        }
        out
    }
}
