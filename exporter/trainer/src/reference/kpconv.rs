//! Rigid KPConv with linear influence (facts §2, §8 items 1–3 and 6–8).

use burn::module::{Module, Param};
use burn::tensor::{Int, Tensor};
use speal_core::model::schema::Scope;

use super::{Loader, Result};

/// Coordinate of the shadow support point (facts §2 step 1, §8 item 8).
const SHADOW: f32 = 1e6;

/// One KPConv layer: `weights` `[K, C_in, C_out]`, `bias` `[C_out]`, constant `kernel_points`
/// `[K, 3]` and the influence extent σ.
#[derive(Module, Debug)]
pub struct KpConv {
    /// `KPConv.weights`, kernel-major `[K, C_in, C_out]` (facts §8 item 3).
    pub weights: Param<Tensor<3>>,
    /// `KPConv.bias`, added after the normalisation (facts §8 item 2).
    pub bias: Param<Tensor<1>>,
    /// `KPConv.kernel_points` `[K, 3]`: a buffer from the checkpoint, not trained (facts §8 item 1).
    pub kernel_points: Tensor<2>,
    /// Influence extent σ (metres).
    pub sigma: f32,
}

impl KpConv {
    /// Loads `KPConv.*` of `scope` for `k` kernel points and `inp → out` channels.
    pub(crate) fn load(
        loader: &Loader<'_>,
        scope: Scope,
        k: usize,
        inp: usize,
        out: usize,
        sigma: f32,
    ) -> Result<Self> {
        Ok(KpConv {
            weights: loader.param(scope, "KPConv.weights", [k, inp, out])?,
            bias: loader.param(scope, "KPConv.bias", [out])?,
            kernel_points: loader.constant(scope, "KPConv.kernel_points", [k, 3])?,
            sigma,
        })
    }

    /// Output channels.
    pub fn out_channels(&self) -> usize {
        self.bias.dims()[0]
    }

    /// `queries` `[M, 3]`, `supports` `[N, 3]`, support features `[N, C_in]`, neighbour table
    /// `[M, H]` (padded with N) → `[M, C_out]`.
    ///
    /// Steps of facts §2: shadow point and zero feature row appended; influence
    /// `max(0, 1 − ‖y − x_k‖/σ)` from direct differences; per-kernel-point aggregation; one matmul
    /// with the weights; division by the number of neighbours whose features sum to a strictly
    /// positive value (clamped ≥ 1); bias.
    pub fn forward(
        &self,
        queries: Tensor<2>,
        supports: Tensor<2>,
        feats: Tensor<2>,
        table: Tensor<2, Int>,
    ) -> Tensor<2> {
        let [m, h] = table.dims();
        let [_, c] = feats.dims();
        let [k, _] = self.kernel_points.dims();
        let device = feats.device();
        let supports = Tensor::cat(vec![supports, Tensor::full([1, 3], SHADOW, &device)], 0);
        let feats = Tensor::cat(vec![feats, Tensor::zeros([1, c], &device)], 0);
        let index = table.reshape([m * h]);

        // y_ih = s_{n_ih} − q_i, then d_ihk = ‖y_ih − x_k‖.
        let rel =
            supports.select(0, index.clone()).reshape([m, h, 1, 3]) - queries.reshape([m, 1, 1, 3]);
        let diff = rel - self.kernel_points.clone().reshape([1, 1, k, 3]);
        let dist = diff.square().sum_dim(3).sqrt().reshape([m, h, k]);
        let influence = dist
            .div_scalar(self.sigma)
            .neg()
            .add_scalar(1.0)
            .clamp_min(0.0);

        // A_ik = Σ_h w_ihk g_ih, then o_i = Σ_k A_ik W_k as one [M, K·C] × [K·C, C_out] product.
        let neigh = feats.select(0, index).reshape([m, h, c]);
        let aggregated = influence.swap_dims(1, 2).matmul(neigh.clone());
        let out = self.out_channels();
        let conv = aggregated
            .reshape([m, k * c])
            .matmul(self.weights.val().reshape([k * c, out]));

        // Neighbours whose feature vector sums to > 0 (facts §8 item 6), clamped to ≥ 1.
        let count = neigh
            .sum_dim(2)
            .greater_elem(0.0)
            .float()
            .sum_dim(1)
            .reshape([m, 1])
            .clamp_min(1.0);
        conv / count + self.bias.val().unsqueeze::<2>()
    }
}
