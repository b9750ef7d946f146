//! Rigid KPConv with linear influence (facts §2, §8 items 1–3 and 6–8).

use burn::module::{Module, Param};
use burn::tensor::{Int, Tensor, TensorData};
use speal_core::model::schema::Scope;

use super::{Loader, Result};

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
    /// Steps of facts §2: zero feature row appended for the shadow neighbour; influence
    /// `max(0, 1 − ‖y − x_k‖/σ)` from direct differences ([`KpConv::influence`]);
    /// per-kernel-point aggregation; one matmul with the weights; division by the number of
    /// neighbours whose features sum to a strictly positive value (clamped ≥ 1); bias.
    pub fn forward(
        &self,
        queries: Tensor<2>,
        supports: Tensor<2>,
        feats: Tensor<2>,
        table: Tensor<2, Int>,
    ) -> Tensor<2> {
        let [m, h] = table.dims();
        let [_, c] = feats.dims();
        let device = feats.device();
        let feats = Tensor::cat(vec![feats, Tensor::zeros([1, c], &device)], 0);
        let influence = self.influence(queries, supports, table.clone());
        let index = table.reshape([m * h]);

        // A_ik = Σ_h w_ihk g_ih, then o_i = Σ_k A_ik W_k as one [M, K·C] × [K·C, C_out] product.
        let neigh = feats.select(0, index).reshape([m, h, c]);
        let aggregated = influence.matmul(neigh.clone());
        let out = self.out_channels();
        let [k, _] = self.kernel_points.dims();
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

    /// The influences `w_ihk = max(0, 1 − ‖(s_{n_ih} − q_i) − x_k‖/σ)` as `[M, K, H]` (facts §2
    /// steps 1–2; the shadow neighbour, index N, has none). They depend on the geometry alone
    /// (no parameter reaches them), so they are computed on the host in one pass, in the
    /// operation order of the elementwise formulation, and uploaded as a constant.
    fn influence(
        &self,
        queries: Tensor<2>,
        supports: Tensor<2>,
        table: Tensor<2, Int>,
    ) -> Tensor<3> {
        let [m, h] = table.dims();
        let [k, _] = self.kernel_points.dims();
        let device = queries.device();
        let host = |t: Tensor<2>| -> Vec<f32> {
            t.into_data()
                .convert::<f32>()
                .try_to_vec::<f32>()
                .unwrap_or_default()
        };
        let (q, s, x) = (
            host(queries),
            host(supports),
            host(self.kernel_points.clone()),
        );
        let n = s.len() / 3;
        let idx: Vec<i64> = table
            .into_data()
            .convert::<i64>()
            .try_to_vec::<i64>()
            .unwrap_or_default();
        let mut w = vec![0f32; m * k * h];
        for i in 0..m {
            let qi = &q[3 * i..3 * i + 3];
            for (slot, &j) in idx[i * h..(i + 1) * h].iter().enumerate() {
                let j = j as usize;
                if j >= n {
                    // The shadow point at 1e6: no influence (facts §8 item 8).
                    continue;
                }
                let y = [s[3 * j] - qi[0], s[3 * j + 1] - qi[1], s[3 * j + 2] - qi[2]];
                for kk in 0..k {
                    let d = [y[0] - x[3 * kk], y[1] - x[3 * kk + 1], y[2] - x[3 * kk + 2]];
                    let dist = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                    w[(i * k + kk) * h + slot] = (-(dist / self.sigma) + 1.0).max(0.0);
                }
            }
        }
        Tensor::from_data(TensorData::new(w, [m, k, h]), &device)
    }
}

#[cfg(test)]
mod tests {
    use burn::module::Param;
    use burn::tensor::{Distribution, Int, Tensor, TensorData};

    use super::super::plain_device;
    use super::KpConv;

    /// The influences of the elementwise formulation: the shadow support at 1e6 appended,
    /// differences, norms and the linear influence as tensor ops, transposed to `[M, K, H]`.
    fn elementwise(conv: &KpConv, q: Tensor<2>, s: Tensor<2>, table: Tensor<2, Int>) -> Tensor<3> {
        let [m, h] = table.dims();
        let [k, _] = conv.kernel_points.dims();
        let s = Tensor::cat(vec![s, Tensor::full([1, 3], 1e6, &plain_device())], 0);
        let rel =
            s.select(0, table.reshape([m * h])).reshape([m, h, 1, 3]) - q.reshape([m, 1, 1, 3]);
        let diff = rel - conv.kernel_points.clone().reshape([1, 1, k, 3]);
        let dist = diff.square().sum_dim(3).sqrt().reshape([m, h, k]);
        dist.div_scalar(conv.sigma)
            .neg()
            .add_scalar(1.0)
            .clamp_min(0.0)
            .swap_dims(1, 2)
    }

    /// The host influences equal the elementwise ones, shadow neighbours included.
    #[test]
    fn host_influence_matches_the_elementwise_formulation() {
        let device = plain_device();
        let (m, n, h, k) = (37, 53, 9, 15);
        let conv = KpConv {
            weights: Param::from_tensor(Tensor::zeros([k, 1, 1], &device)),
            bias: Param::from_tensor(Tensor::zeros([1], &device)),
            kernel_points: Tensor::random([k, 3], Distribution::Uniform(-0.8, 0.8), &device),
            sigma: 0.6,
        };
        let q = Tensor::random([m, 3], Distribution::Uniform(-1.0, 1.0), &device);
        let s = Tensor::random([n, 3], Distribution::Uniform(-1.0, 1.0), &device);
        // Neighbour rows of distinct supports, the last two slots of every third row shadows.
        let idx: Vec<i64> = (0..m * h)
            .map(|x| {
                let (i, slot) = (x / h, x % h);
                if i % 3 == 0 && slot >= h - 2 {
                    n as i64
                } else {
                    ((i * 7 + slot * 5) % n) as i64
                }
            })
            .collect();
        let table = Tensor::<2, Int>::from_data(TensorData::new(idx, [m, h]), &device);
        let host = conv.influence(q.clone(), s.clone(), table.clone());
        let literal = elementwise(&conv, q, s, table);
        let diff = (host - literal.clone()).abs().max().into_scalar::<f32>();
        let positive = literal.greater_elem(0.0).int().sum().into_scalar::<i64>();
        assert!(positive > 100, "too few nonzero influences: {positive}");
        assert!(diff <= 1e-6, "max |Δ| = {diff}");
    }
}
