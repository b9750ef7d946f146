//! Point-to-node partition (facts §5.2): every fine point goes to its nearest node, every node
//! lists its own `K` nearest points as its patch.
//!
//! Distances are GeoTransformer's expanded formula with the nodes as the left operand, exactly
//! as `pairwise_distance(nodes, points)` computes them ([`expanded_sq_distance`]). Instead of the
//! official `M × N_f` matrix with `1e12` fills, the points are bucketed per node (a counting
//! sort, stable in the point index) and each bucket is ordered on its own: the same result in
//! `O(N_f)` memory.

use core::cmp::Ordering;

use crate::error::{CloudId, Error, Result, Shortage};
use crate::input::Point;
use crate::transformer::geometry::{expanded_sq_distance, sq_norms};

/// The partition of one cloud, borrowed from the workspace.
///
/// Indices are local to the cloud: fine points `0..N_f`, nodes `0..M`; the patch padding index
/// is `N_f` ([`Partition::pad`], facts §8 item 14).
#[derive(Debug, Clone, Copy)]
pub struct Partition<'w> {
    /// `point_to_node[j]`: the node nearest to fine point `j` (first index on exact ties).
    pub point_to_node: &'w [u32],
    /// Number of fine points assigned to each node; a node is non-empty when this is `> 0`.
    pub node_sizes: &'w [u32],
    /// `knn[m·K .. (m+1)·K]`: the patch of node `m`, its own points nearest first, padded with
    /// `N_f` when the node has fewer than `K` points.
    pub knn: &'w [u32],
    /// Patch size `K`.
    pub k: usize,
}

impl Partition<'_> {
    /// Fine point count `N_f`, which is also the padding index of the patches.
    pub fn num_fine(&self) -> usize {
        self.point_to_node.len()
    }

    /// The padding index `N_f`.
    pub fn pad(&self) -> u32 {
        self.point_to_node.len() as u32
    }

    /// Node count `M`.
    pub fn num_nodes(&self) -> usize {
        self.node_sizes.len()
    }

    /// `node_mask[m]`: whether node `m` has at least one point.
    pub fn node_mask(&self, m: usize) -> bool {
        self.node_sizes.get(m).is_some_and(|&n| n > 0)
    }

    /// The patch of node `m` (`K` indices, padded with `N_f`); empty past the last node.
    pub fn knn_row(&self, m: usize) -> &[u32] {
        self.knn.get(m * self.k..(m + 1) * self.k).unwrap_or(&[])
    }

    /// `knn_mask[m, t]`: whether slot `t` of node `m`'s patch holds a point.
    pub fn knn_mask(&self, m: usize, t: usize) -> bool {
        self.knn_row(m).get(t).is_some_and(|&j| j != self.pad())
    }
}

/// Output storage of one cloud's partition (at least `N_f`, `M` and `M·K` elements).
#[derive(Debug)]
pub struct PartitionBuffers<'w> {
    /// Receives `point_to_node`.
    pub point_to_node: &'w mut [u32],
    /// Receives the node sizes.
    pub node_sizes: &'w mut [u32],
    /// Receives the patches.
    pub knn: &'w mut [u32],
}

/// Scratch of one partition (at least `N_f`, `N_f`, `M` and `M` elements); free afterwards.
#[derive(Debug)]
pub struct PartitionScratch<'s> {
    /// Each point's distance to its node.
    pub keys: &'s mut [f32],
    /// The points in bucket order.
    pub order: &'s mut [u32],
    /// Bucket cursors.
    pub offsets: &'s mut [u32],
    /// `‖n‖²` of the nodes.
    pub node_sq: &'s mut [f32],
}

/// Checks that every point of `points` is finite; the error names `cloud` and the index of the
/// first offending point *within `points`* (a fine-level, node or skeleton index).
pub fn check_finite(cloud: CloudId, points: &[Point]) -> Result<()> {
    match points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        Some(index) => Err(Error::NonFiniteCoordinate {
            cloud,
            index: index as u32,
        }),
        None => Ok(()),
    }
}

/// `point_to_node_partition(fine, nodes, k)` of one cloud (facts §5.2).
///
/// * `point_to_node[j] = argmin_m S_mj` with `S` the expanded distance (first index on exact
///   ties);
/// * node `m` is non-empty when some point is assigned to it;
/// * the patch of `m` lists the `K` assigned points with the smallest `S_mj`, ascending, exact
///   ties by ascending point index (torch's top-k leaves their order unspecified), then the
///   padding index `N_f`.
///
/// The key is [`expanded_sq_distance`], the clamped expanded square the official code ranks.
///
/// Errors: no nodes → [`Error::TooFewPoints`] (`Superpoints`); fewer than `K` fine points →
/// [`Error::TooFewPoints`] (`FinePoints`, as the official top-k would fail); a non-finite node
/// or fine point → [`Error::NonFiniteCoordinate`] (index within `nodes`, then within `fine`);
/// short buffers or `k = 0` → [`Error::Internal`].
pub fn point_to_node_partition<'w>(
    cloud: CloudId,
    fine: &[Point],
    nodes: &[Point],
    k: usize,
    out: PartitionBuffers<'w>,
    scratch: PartitionScratch<'_>,
) -> Result<Partition<'w>> {
    let (nf, m) = (fine.len(), nodes.len());
    if m == 0 {
        return Err(Error::TooFewPoints {
            cloud,
            what: Shortage::Superpoints,
            needed: 1,
            found: 0,
        });
    }
    if nf < k {
        return Err(Error::TooFewPoints {
            cloud,
            what: Shortage::FinePoints,
            needed: k as u32,
            found: nf as u32,
        });
    }
    check_finite(cloud, nodes)?;
    check_finite(cloud, fine)?;
    let mk = m.checked_mul(k).ok_or(Error::Internal)?;
    if k == 0 || u32::try_from(nf).is_err() {
        return Err(Error::Internal);
    }
    let (Some(p2n), Some(sizes), Some(knn)) = (
        out.point_to_node.get_mut(..nf),
        out.node_sizes.get_mut(..m),
        out.knn.get_mut(..mk),
    ) else {
        return Err(Error::Internal);
    };
    let (Some(keys), Some(order), Some(offsets), Some(node_sq)) = (
        scratch.keys.get_mut(..nf),
        scratch.order.get_mut(..nf),
        scratch.offsets.get_mut(..m),
        scratch.node_sq.get_mut(..m),
    ) else {
        return Err(Error::Internal);
    };

    // Nearest node of every point; `keys` holds ‖p‖² first, then the squared distance to it.
    sq_norms(nodes, node_sq);
    sq_norms(fine, keys);
    sizes.fill(0);
    for ((p, key), owner) in fine.iter().zip(keys.iter_mut()).zip(p2n.iter_mut()) {
        let pp = *key;
        let mut best = 0usize;
        let mut best_d = f32::INFINITY;
        for (i, (n, &nn)) in nodes.iter().zip(node_sq.iter()).enumerate() {
            let d = expanded_sq_distance(n, p, nn, pp);
            if d < best_d {
                best = i;
                best_d = d;
            }
        }
        *owner = best as u32;
        *key = best_d;
        sizes[best] += 1;
    }

    // Counting sort by node, stable in the point index: offsets end as each bucket's end.
    let mut start = 0u32;
    for (o, &s) in offsets.iter_mut().zip(sizes.iter()) {
        *o = start;
        start += s;
    }
    for (j, &owner) in p2n.iter().enumerate() {
        let o = &mut offsets[owner as usize];
        order[*o as usize] = j as u32;
        *o += 1;
    }

    let pad = nf as u32;
    let keys = &*keys;
    let by_key = |a: &u32, b: &u32| -> Ordering {
        keys[*a as usize]
            .total_cmp(&keys[*b as usize])
            .then(a.cmp(b))
    };
    for ((row, &end), &size) in knn
        .chunks_exact_mut(k)
        .zip(offsets.iter())
        .zip(sizes.iter())
    {
        let (end, size) = (end as usize, size as usize);
        let bucket = &mut order[end - size..end];
        let take = size.min(k);
        if size > k {
            bucket.select_nth_unstable_by(k - 1, by_key);
        }
        bucket[..take].sort_unstable_by(by_key);
        row[..take].copy_from_slice(&bucket[..take]);
        row[take..].fill(pad);
    }
    Ok(Partition {
        point_to_node: p2n,
        node_sizes: sizes,
        knn,
        k,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run<const NF: usize, const M: usize, const MK: usize>(
        fine: &[Point; NF],
        nodes: &[Point; M],
        k: usize,
    ) -> ([u32; NF], [u32; M], [u32; MK]) {
        let (mut p2n, mut sizes, mut knn) = ([0u32; NF], [0u32; M], [0u32; MK]);
        let (mut keys, mut order, mut offsets, mut node_sq) =
            ([0f32; NF], [0u32; NF], [0u32; M], [0f32; M]);
        point_to_node_partition(
            CloudId::Ref,
            fine,
            nodes,
            k,
            PartitionBuffers {
                point_to_node: &mut p2n,
                node_sizes: &mut sizes,
                knn: &mut knn,
            },
            PartitionScratch {
                keys: &mut keys,
                order: &mut order,
                offsets: &mut offsets,
                node_sq: &mut node_sq,
            },
        )
        .unwrap();
        (p2n, sizes, knn)
    }

    #[test]
    fn small_partition_by_hand() {
        let nodes = [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [50.0, 0.0, 0.0]];
        let fine = [
            [1.0, 0.0, 0.0],
            [9.0, 0.0, 0.0],
            [0.5, 0.0, 0.0],
            [8.0, 0.0, 0.0],
            [2.0, 0.0, 0.0],
        ];
        let (p2n, sizes, knn) = run::<5, 3, 6>(&fine, &nodes, 2);
        assert_eq!(p2n, [0, 1, 0, 1, 0]);
        assert_eq!(sizes, [3, 2, 0]);
        // Node 0 keeps its two nearest (2 then 0), node 1 both, node 2 is all padding.
        assert_eq!(knn, [2, 0, 1, 3, 5, 5]);
    }

    #[test]
    fn exact_ties_take_the_first_node_and_the_first_point() {
        let nodes = [[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let fine = [[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]];
        let (p2n, sizes, knn) = run::<3, 2, 6>(&fine, &nodes, 3);
        assert_eq!(p2n, [0, 0, 0]);
        assert_eq!(sizes, [3, 0]);
        assert_eq!(knn, [0, 1, 2, 3, 3, 3]);
    }

    #[test]
    fn degenerate_input_is_refused() {
        let (mut a, mut b, mut c) = ([0u32; 4], [0u32; 2], [0u32; 8]);
        let (mut d, mut e, mut f, mut g) = ([0f32; 4], [0u32; 4], [0u32; 2], [0f32; 2]);
        let mut call = |fine: &[Point], nodes: &[Point], k| {
            point_to_node_partition(
                CloudId::Src,
                fine,
                nodes,
                k,
                PartitionBuffers {
                    point_to_node: &mut a,
                    node_sizes: &mut b,
                    knn: &mut c,
                },
                PartitionScratch {
                    keys: &mut d,
                    order: &mut e,
                    offsets: &mut f,
                    node_sq: &mut g,
                },
            )
            .map(|_| ())
        };
        let p = [[0.0f32; 3]; 4];
        assert_eq!(
            call(&p[..3], &p[..1], 4),
            Err(Error::TooFewPoints {
                cloud: CloudId::Src,
                what: Shortage::FinePoints,
                needed: 4,
                found: 3
            })
        );
        assert_eq!(
            call(&p, &[], 2),
            Err(Error::TooFewPoints {
                cloud: CloudId::Src,
                what: Shortage::Superpoints,
                needed: 1,
                found: 0
            })
        );
        let mut q = p;
        q[2][1] = f32::NAN;
        assert_eq!(
            call(&q, &p[..2], 2),
            Err(Error::NonFiniteCoordinate {
                cloud: CloudId::Src,
                index: 2
            })
        );
        // Buffers sized for two nodes cannot hold three.
        assert_eq!(call(&p, &p[..3], 2), Err(Error::Internal));
    }
}
