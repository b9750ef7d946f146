//! Voxel-grid downsampling to voxel centroids (the 0.3 m voxels of the paper's preprocessing),
//! and nearest-neighbour statistics used for the pairs' overlap.

use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// The centroid of the points in each occupied cubic voxel of edge `size`, in the order of the
/// voxels' integer keys (x, then y, then z), so the result does not depend on the input order
/// beyond the summation order within a voxel, which is the input's.
pub fn downsample(points: &[[f64; 3]], size: f64) -> Vec<[f32; 3]> {
    let key = |p: &[f64; 3]| p.map(|v| (v / size).floor() as i64);
    let mut order: Vec<usize> = (0..points.len()).collect();
    order.sort_by_key(|&i| key(&points[i]));
    let mut out = Vec::new();
    let mut k = 0;
    while k < order.len() {
        let first = key(&points[order[k]]);
        let mut sum = [0.0f64; 3];
        let mut n = 0usize;
        while k < order.len() && key(&points[order[k]]) == first {
            let p = points[order[k]];
            for (s, v) in sum.iter_mut().zip(p) {
                *s += v;
            }
            n += 1;
            k += 1;
        }
        out.push(sum.map(|s| (s / n as f64) as f32));
    }
    out
}

/// Fraction of `query` points with a `target` point within `radius`.
pub fn fraction_within(query: &[[f32; 3]], target: &[[f32; 3]], radius: f32) -> f64 {
    if query.is_empty() || target.is_empty() {
        return 0.0;
    }
    let tree: ImmutableKdTree<f32, 3> = ImmutableKdTree::new_from_slice(target);
    let r2 = radius * radius;
    let hits = query
        .iter()
        .filter(|q| tree.nearest_one::<SquaredEuclidean>(q).distance <= r2)
        .count();
    hits as f64 / query.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centroids_per_voxel() {
        let pts = [
            [0.1, 0.1, 0.1],
            [0.2, 0.2, 0.2],
            [1.0, 0.1, 0.1],
            [-0.1, 0.0, 0.0],
        ];
        let v = downsample(&pts, 0.5);
        assert_eq!(
            v,
            vec![[-0.1, 0.0, 0.0], [0.15, 0.15, 0.15], [1.0, 0.1, 0.1]]
        );
        let far = [[5.0f32, 5.0, 5.0]];
        assert_eq!(fraction_within(&v, &v, 0.01), 1.0);
        assert_eq!(fraction_within(&far, &v, 1.0), 0.0);
    }
}
