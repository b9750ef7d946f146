//! Airborne laser scanners of the `forest` setting (GermanyForest3D's ALS and ULS point
//! clouds): parallel flight lines, a scan angle across the line and a first return per pulse.
//!
//! - ALS (airborne, crewed aircraft): about 10 pulses/m² from 800 m above ground, scan angles
//!   within ±15° of nadir (a typical state-survey acquisition); range noise 5 cm.
//! - ULS (UAV-borne): several hundred pulses/m² from 80 m, scan angles up to ±60° with pulses
//!   from several flight lines and a ±10° forward tilt, so stems and crown sides are seen
//!   obliquely; range noise 2 cm.

use rand::Rng;

use super::noise::gaussian;
use super::raycast::{Scene, V3, mix64};

/// Parameters of an airborne scanner.
#[derive(Debug, Clone)]
pub struct AirborneScanner {
    /// Flying height above the plot's mean ground, metres.
    pub altitude: f64,
    /// Pulses per square metre of the scanned area.
    pub pulse_density: f64,
    /// Largest scan angle from nadir across the flight line, degrees.
    pub max_scan_deg: f64,
    /// Largest forward or backward tilt along the flight line, degrees.
    pub max_tilt_deg: f64,
    /// Distance between flight lines, metres.
    pub line_spacing: f64,
    /// Range noise (1σ), metres.
    pub range_sigma: f64,
}

impl AirborneScanner {
    /// Crewed-aircraft ALS: sparse, near nadir.
    pub fn als() -> Self {
        AirborneScanner {
            altitude: 800.0,
            pulse_density: 10.0,
            max_scan_deg: 15.0,
            max_tilt_deg: 0.0,
            line_spacing: 300.0,
            range_sigma: 0.05,
        }
    }

    /// UAV-borne ULS: dense, oblique.
    pub fn uls() -> Self {
        AirborneScanner {
            altitude: 80.0,
            pulse_density: 60.0,
            max_scan_deg: 60.0,
            max_tilt_deg: 10.0,
            line_spacing: 30.0,
            range_sigma: 0.02,
        }
    }

    /// Scans the rectangle `[x0, x1] × [y0, y1]` (pulse targets on the ground plane at height
    /// `ground`); the first returns in the world frame.
    pub fn scan(
        &self,
        scene: &Scene,
        area: [f64; 4],
        ground: f64,
        rng: &mut impl Rng,
        key: u64,
    ) -> Vec<[f64; 3]> {
        let [x0, x1, y0, y1] = area;
        let n = ((x1 - x0) * (y1 - y0) * self.pulse_density).round() as usize;
        let reach = self.altitude * self.max_scan_deg.to_radians().tan();
        let line_offset: f64 = rng.random_range(0.0..self.line_spacing);
        let mut out = Vec::with_capacity(n);
        for k in 0..n {
            let tx = rng.random_range(x0..x1);
            let ty = rng.random_range(y0..y1);
            // A flight line (along y) within reach of the target, chosen at random.
            let first = ((tx - reach - line_offset) / self.line_spacing).ceil();
            let last = ((tx + reach - line_offset) / self.line_spacing).floor();
            let pick: f64 = rng.random();
            let line = if last >= first {
                (first + (pick * (last - first + 1.0)).floor().min(last - first))
                    * self.line_spacing
                    + line_offset
            } else {
                tx
            };
            let tilt = rng.random_range(-1.0..=1.0) * self.max_tilt_deg.to_radians();
            let noise = gaussian(rng) * self.range_sigma;
            let sensor = V3::new(
                line,
                ty - self.altitude * tilt.tan(),
                ground + self.altitude,
            );
            let dir = (V3::new(tx, ty, ground) - sensor).normalize();
            if let Some(t) = scene.cast(&sensor, &dir, 3.0 * self.altitude, mix64(key ^ k as u64)) {
                out.push((sensor + dir * (t + noise)).into());
            }
        }
        out
    }
}
