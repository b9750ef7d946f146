//! The Skeleton Extraction Module forward pass (spec §2): convex weights over the superpoints,
//! skeleton points `S = Wᵀ P̂`, skeletal features `F̂_s = Wᵀ F̂` and radii `R = Wᵀ D`.

use crate::arena::{Capacity, Carver};
use crate::config::ModelConfig;
use crate::error::{CloudId, Error, Result};
use crate::input::Point;
use crate::linalg::dense::linear;
use crate::linalg::{MatMut, MatRef, gemm};
use crate::nn::{layer_norm, relu, softmax_strided};
use crate::skeleton::params::SemWeights;
use crate::skeleton::plan;
use crate::transformer::geometry::distance;
use crate::transformer::{CloudInput, check_superpoints};

/// The skeleton of one cloud, borrowed from the workspace.
#[derive(Debug, Clone, Copy)]
pub struct Skeleton<'w> {
    /// Skeleton points `S` (N_s).
    pub points: &'w [Point],
    /// Radii `R` (N_s), non-negative.
    pub radii: &'w [f32],
    /// Skeletal features `F̂_s` (N_s × C_c, row-major).
    pub feats: &'w [f32],
    /// Convex weights `W` (n × N_s, row-major): each column sums to 1.
    pub weights: &'w [f32],
}

/// Runs the SEM on both clouds. Takes the regions of [`plan::region`] from `carver` (nothing
/// without a skeleton branch, in which case the result is `None`).
pub fn extract<'w>(
    config: &ModelConfig,
    cap: &Capacity,
    weights: Option<&SemWeights<'_>>,
    clouds: [CloudInput<'_>; 2],
    carver: &mut Carver<'w>,
) -> Result<Option<[Skeleton<'w>; 2]>> {
    for (id, c) in [CloudId::Ref, CloudId::Src].into_iter().zip(&clouds) {
        check_superpoints(config, cap, id, c)?;
    }
    let ns = config.skeleton.num_skeleton as usize;
    let elems = |i: usize| -> Result<usize> {
        plan::region(config, cap, i)
            .map(|r| r.bytes / 4)
            .ok_or(Error::Internal)
    };
    let points = carver.take::<f32>(elems(0)?)?;
    let radii = carver.take::<f32>(elems(1)?)?;
    let feats = carver.take::<f32>(elems(2)?)?;
    let hidden1 = carver.take::<f32>(elems(3)?)?;
    let hidden2 = carver.take::<f32>(elems(4)?)?;
    let wbuf = carver.take::<f32>(elems(5)?)?;
    let dist = carver.take::<f32>(elems(6)?)?;
    let pack = carver.take::<f32>(elems(7)?)?;
    if ns == 0 {
        return Ok(None);
    }
    let w = weights.ok_or(Error::Internal)?;
    let c = config.coarse_channels();
    let [h1, h2] = config.skeleton.mlp_hidden.map(usize::from);

    let (p_ref, p_src) = points.split_at_mut(ns * 3);
    let (r_ref, r_src) = radii.split_at_mut(ns);
    let (f_ref, f_src) = feats.split_at_mut(ns * c);
    let (w_ref, w_src) = wbuf.split_at_mut(wbuf.len() / 2);
    let outs = [(p_ref, r_ref, f_ref, w_ref), (p_src, r_src, f_src, w_src)];
    let mut result: heapless::Vec<Skeleton<'w>, 2> = heapless::Vec::new();
    for (cloud, (pts, rad, fs, wb)) in clouds.iter().zip(outs) {
        let n = cloud.points.len();
        let h1b = &mut hidden1[..n * h1];
        let h2b = &mut hidden2[..n * h2];
        let wb = &mut wb[..n * ns];
        // Weight MLP: Linear → LayerNorm → ReLU → Linear → LayerNorm → ReLU → Linear.
        linear(cloud.feats, n, c, &w.fc1.weight, &w.fc1.bias, h1, h1b, pack)?;
        layer_norm(h1b, h1, &w.norm1)?;
        relu(h1b);
        linear(h1b, n, h1, &w.fc2.weight, &w.fc2.bias, h2, h2b, pack)?;
        layer_norm(h2b, h2, &w.norm2)?;
        relu(h2b);
        linear(h2b, n, h2, &w.fc3.weight, &w.fc3.bias, ns, wb, pack)?;
        // Convex weights: softmax over the superpoints, per skeleton point (column).
        for j in 0..ns {
            softmax_strided(wb, j, ns, n);
        }
        let wt = MatRef::new(wb, ns, n, 1, ns).ok_or(Error::Internal)?;
        // S = Wᵀ P̂.
        let pflat: &[f32] = bytemuck::cast_slice(cloud.points);
        let pm = MatRef::row_major(pflat, n, 3).ok_or(Error::Internal)?;
        let mut sm = MatMut::row_major(pts, ns, 3).ok_or(Error::Internal)?;
        gemm(1.0, wt, pm, 0.0, &mut sm, pack)
            .then_some(())
            .ok_or(Error::Internal)?;
        // F̂_s = Wᵀ F̂.
        let fm = MatRef::row_major(cloud.feats, n, c).ok_or(Error::Internal)?;
        let mut fsm = MatMut::row_major(fs, ns, c).ok_or(Error::Internal)?;
        gemm(1.0, wt, fm, 0.0, &mut fsm, pack)
            .then_some(())
            .ok_or(Error::Internal)?;
        // D_i = min_j ‖p̂_i − s_j‖, R = Wᵀ D (≥ 0: W and D are).
        let pts: &'w [f32] = pts;
        let skel: &'w [Point] = bytemuck::cast_slice(pts);
        for (d, p) in dist[..n].iter_mut().zip(cloud.points) {
            *d = skel
                .iter()
                .map(|s| distance(p, s))
                .fold(f32::INFINITY, f32::min);
        }
        let dm = MatRef::row_major(&dist[..n], n, 1).ok_or(Error::Internal)?;
        let mut rm = MatMut::row_major(rad, ns, 1).ok_or(Error::Internal)?;
        gemm(1.0, wt, dm, 0.0, &mut rm, pack)
            .then_some(())
            .ok_or(Error::Internal)?;
        let wb: &'w [f32] = wb;
        result
            .push(Skeleton {
                points: skel,
                radii: rad,
                feats: fs,
                weights: wb,
            })
            .map_err(|_| Error::Internal)?;
    }
    let b = result.pop().ok_or(Error::Internal)?;
    let a = result.pop().ok_or(Error::Internal)?;
    Ok(Some([a, b]))
}
