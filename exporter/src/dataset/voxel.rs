//! Voxel-centroid downsampling, the offline preparation of LiDAR scans (facts §1.1).
//!
//! The engine's stage 0 is the cloud as given (facts §1.4): raw KITTI scans (~120 000 points)
//! are first reduced to one point per occupied `voxel`-sized cell, the mean of the points in
//! it, as the official preparation does with a 0.3 m grid. The grid is anchored at
//! `min − voxel/2` per axis (the convention of the tool the official preparation used), the
//! means are taken in f64 and rounded once to f32, and the output is ordered by cell
//! (x index fastest, then y, then z), so it does not depend on the input order beyond the
//! rounding of the sums.

use std::collections::BTreeMap;

use speal_core::input::Point;

/// One point per occupied cell of a `voxel`-sized grid: the centroid of the cell's points.
///
/// Non-finite points are ignored; an empty input, or a `voxel` that is not finite and
/// positive, returns the finite input points unchanged (nothing to downsample by).
pub fn voxel_downsample(points: &[Point], voxel: f32) -> Vec<Point> {
    let finite: Vec<[f64; 3]> = points
        .iter()
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .map(|p| p.map(f64::from))
        .collect();
    let v = f64::from(voxel);
    if finite.is_empty() || !(v.is_finite() && v > 0.0) {
        return finite.iter().map(|p| p.map(|c| c as f32)).collect();
    }
    let mut origin = [f64::INFINITY; 3];
    for p in &finite {
        for (o, c) in origin.iter_mut().zip(p) {
            *o = o.min(*c);
        }
    }
    let origin = origin.map(|m| m - v / 2.0);
    // Cell key ordered z, y, x so the map iterates with x fastest.
    let mut cells: BTreeMap<[i64; 3], ([f64; 3], u32)> = BTreeMap::new();
    for p in &finite {
        let idx: [i64; 3] = core::array::from_fn(|a| ((p[a] - origin[a]) / v).floor() as i64);
        let e = cells
            .entry([idx[2], idx[1], idx[0]])
            .or_insert(([0.0; 3], 0));
        for (sum, c) in e.0.iter_mut().zip(p) {
            *sum += c;
        }
        e.1 += 1;
    }
    cells
        .values()
        .map(|(sum, n)| sum.map(|s| (s / f64::from(*n)) as f32))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centroids_of_hand_built_cells() {
        // Minimum (0, 0, 0): the grid starts at −0.5 with voxel 1, so cells are [−0.5, 0.5),
        // [0.5, 1.5), … per axis.
        let pts = [
            [0.0, 0.0, 0.0],
            [0.4, 0.2, -0.0],
            [0.2, 0.1, 0.3],
            [1.0, 0.0, 0.0],
            [1.4, 0.0, 0.0],
            [0.0, 0.0, 2.0],
            [f32::NAN, 0.0, 0.0],
        ];
        let out = voxel_downsample(&pts, 1.0);
        assert_eq!(out.len(), 3);
        let close = |a: Point, b: [f64; 3]| {
            a.iter()
                .zip(b)
                .all(|(x, y)| (f64::from(*x) - y).abs() < 1e-6)
        };
        assert!(close(out[0], [0.2, 0.1, 0.1]), "{:?}", out[0]);
        assert!(close(out[1], [1.2, 0.0, 0.0]), "{:?}", out[1]);
        assert!(close(out[2], [0.0, 0.0, 2.0]), "{:?}", out[2]);
    }

    #[test]
    fn brute_force_cell_count_and_means() {
        let mut rng = crate::blob::SplitMix64(5);
        let pts: Vec<Point> = (0..3000)
            .map(|_| [0, 1, 2].map(|_| rng.next_f32() * 10.0))
            .collect();
        let voxel = 0.7f32;
        let out = voxel_downsample(&pts, voxel);
        // Independent grouping: every point to the output point of its own cell, by brute
        // force over the occupied cells (the cell of a centroid is the cell of its points).
        let mn = (0..3)
            .map(|a| {
                pts.iter()
                    .map(|p| f64::from(p[a]))
                    .fold(f64::INFINITY, f64::min)
            })
            .collect::<Vec<_>>();
        let cell = |p: [f64; 3]| -> [i64; 3] {
            core::array::from_fn(|a| ((p[a] - (mn[a] - 0.35)) / 0.7f64).floor() as i64)
        };
        let mut groups: std::collections::HashMap<[i64; 3], Vec<[f64; 3]>> = Default::default();
        for p in &pts {
            let q = p.map(f64::from);
            groups.entry(cell(q)).or_default().push(q);
        }
        assert_eq!(out.len(), groups.len());
        for o in &out {
            let g = &groups[&cell(o.map(f64::from))];
            for a in 0..3 {
                let mean = g.iter().map(|p| p[a]).sum::<f64>() / g.len() as f64;
                assert!((f64::from(o[a]) - mean).abs() < 1e-5);
            }
        }
    }
}
