//! Linear, GroupNorm, LayerNorm and the backbone blocks (facts §3.1–3.2, §4.3).

use burn::module::{Module, Param};
use burn::tensor::activation::leaky_relu;
use burn::tensor::{Int, Tensor};
use speal_core::model::schema::Scope;

use super::kpconv::KpConv;
use super::{GROUP_NORM_EPS, LAYER_NORM_EPS, LEAKY_SLOPE, Loader, Result};

/// `nn.Linear` with the PyTorch layout: `weight` `[out, in]`, `bias` `[out]`.
#[derive(Module, Debug)]
pub struct Linear {
    /// `weight` `[out, in]`.
    pub weight: Param<Tensor<2>>,
    /// `bias` `[out]`.
    pub bias: Param<Tensor<1>>,
}

impl Linear {
    /// `[N, in]` → `[N, out]`.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        x.matmul(self.weight.val().transpose()) + self.bias.val().unsqueeze::<2>()
    }
}

impl Linear {
    /// Loads `{names.0}` `[out, inp]` and `{names.1}` `[out]` of `scope`.
    pub(crate) fn load(
        loader: &Loader<'_>,
        scope: Scope,
        names: (&'static str, &'static str),
        inp: usize,
        out: usize,
    ) -> Result<Self> {
        Ok(Linear {
            weight: loader.param(scope, names.0, [out, inp])?,
            bias: loader.param(scope, names.1, [out])?,
        })
    }
}

/// `nn.LayerNorm` over the last dimension (facts §4.3, spec §2): biased variance, eps 1e-5,
/// per-channel affine map.
#[derive(Module, Debug)]
pub struct LayerNorm {
    /// γ `[C]`.
    pub weight: Param<Tensor<1>>,
    /// β `[C]`.
    pub bias: Param<Tensor<1>>,
}

impl LayerNorm {
    /// Loads `{names.0}`, `{names.1}` (both `[c]`) of `scope`.
    pub(crate) fn load(
        loader: &Loader<'_>,
        scope: Scope,
        names: (&'static str, &'static str),
        c: usize,
    ) -> Result<Self> {
        Ok(LayerNorm {
            weight: loader.param(scope, names.0, [c])?,
            bias: loader.param(scope, names.1, [c])?,
        })
    }

    /// `[N, C]` → `[N, C]`.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let mean = x.clone().mean_dim(1);
        let centred = x - mean;
        let var = centred.clone().square().mean_dim(1);
        let normed = centred / var.add_scalar(LAYER_NORM_EPS).sqrt();
        normed * self.weight.val().unsqueeze::<2>() + self.bias.val().unsqueeze::<2>()
    }
}

/// GroupNorm over all rows of a stacked level (facts §3.1, §8 item 10): `groups` groups of
/// consecutive channels, statistics over the group's channels × every point, biased variance,
/// eps 1e-5, then the per-channel affine map.
#[derive(Module, Debug)]
pub struct GroupNorm {
    /// γ `[C]`.
    pub weight: Param<Tensor<1>>,
    /// β `[C]`.
    pub bias: Param<Tensor<1>>,
    /// Group count G.
    pub groups: usize,
}

impl GroupNorm {
    fn load(
        loader: &Loader<'_>,
        scope: Scope,
        names: [&'static str; 2],
        c: usize,
        groups: usize,
    ) -> Result<Self> {
        Ok(GroupNorm {
            weight: loader.param(scope, names[0], [c])?,
            bias: loader.param(scope, names[1], [c])?,
            groups,
        })
    }

    /// `[N, C]` → `[N, C]`.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let [n, c] = x.dims();
        let g = self.groups;
        let count = (n * (c / g)) as f64;
        let group_mean = |t: Tensor<3>| {
            let per_row = t.sum_dim(2).reshape([n, g]);
            sum_rows(per_row).div_scalar(count).reshape([1, g, 1])
        };
        let x = x.reshape([n, g, c / g]);
        let mean = group_mean(x.clone());
        let centred = x - mean;
        let var = group_mean(centred.clone().square());
        let normed = (centred / var.add_scalar(GROUP_NORM_EPS).sqrt()).reshape([n, c]);
        normed * self.weight.val().unsqueeze::<2>() + self.bias.val().unsqueeze::<2>()
    }
}

/// Rows summed per column, `[N, C]` → `[1, C]`, as a tree of 32-row partial sums. A level holds
/// tens of thousands of rows; one running f32 sum over them (what a plain `sum_dim` does on the
/// CPU backend) drifts by ~1e-5 relative, while PyTorch's cascaded sums do not — this keeps the
/// GroupNorm statistics, and so the golden comparison, at the 1e-6 level.
pub fn sum_rows(mut x: Tensor<2>) -> Tensor<2> {
    const BLOCK: usize = 32;
    loop {
        let [n, c] = x.dims();
        if n <= BLOCK {
            return x.sum_dim(0);
        }
        let padded = n.div_ceil(BLOCK) * BLOCK;
        if padded > n {
            let zeros = Tensor::zeros([padded - n, c], &x.device());
            x = Tensor::cat(vec![x, zeros], 0);
        }
        x = x
            .reshape([padded / BLOCK, BLOCK, c])
            .sum_dim(1)
            .reshape([padded / BLOCK, c]);
    }
}

/// `UnaryBlock` (Linear → GroupNorm → optional LeakyReLU 0.1) and `LastUnaryBlock` (Linear only),
/// facts §3.2.
#[derive(Module, Debug)]
pub struct UnaryBlock {
    /// `mlp`.
    pub mlp: Linear,
    /// `norm.norm`; `None` for `LastUnaryBlock`.
    pub norm: Option<GroupNorm>,
    /// Whether LeakyReLU follows the norm.
    pub relu: bool,
}

impl UnaryBlock {
    /// Loads `{prefix}mlp.*` and, with `groups`, `{prefix}norm.norm.*` (`names` = the four local
    /// names: mlp weight, mlp bias, norm weight, norm bias).
    pub(crate) fn load(
        loader: &Loader<'_>,
        scope: Scope,
        names: [&'static str; 4],
        (inp, out): (usize, usize),
        groups: Option<usize>,
        relu: bool,
    ) -> Result<Self> {
        let mlp = Linear {
            weight: loader.param(scope, names[0], [out, inp])?,
            bias: loader.param(scope, names[1], [out])?,
        };
        let norm = match groups {
            Some(g) => Some(GroupNorm::load(
                loader,
                scope,
                [names[2], names[3]],
                out,
                g,
            )?),
            None => None,
        };
        Ok(UnaryBlock { mlp, norm, relu })
    }

    /// `[N, in]` → `[N, out]`.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let mut x = self.mlp.forward(x);
        if let Some(norm) = &self.norm {
            x = norm.forward(x);
        }
        if self.relu {
            x = leaky_relu(x, LEAKY_SLOPE);
        }
        x
    }
}

/// Local names of a unary block under a prefix.
macro_rules! unary_names {
    ($p:literal) => {
        [
            concat!($p, "mlp.weight"),
            concat!($p, "mlp.bias"),
            concat!($p, "norm.norm.weight"),
            concat!($p, "norm.norm.bias"),
        ]
    };
}
pub(crate) use unary_names;

/// `ConvBlock`: KPConv → GroupNorm → LeakyReLU 0.1 (facts §3.2; `encoder1_1`).
#[derive(Module, Debug)]
pub struct ConvBlock {
    /// `KPConv`.
    pub kpconv: KpConv,
    /// `norm.norm`.
    pub norm: GroupNorm,
}

impl ConvBlock {
    /// Loads the block of `scope`.
    pub(crate) fn load(
        loader: &Loader<'_>,
        scope: Scope,
        k: usize,
        (inp, out): (usize, usize),
        sigma: f32,
        groups: usize,
    ) -> Result<Self> {
        Ok(ConvBlock {
            kpconv: KpConv::load(loader, scope, k, inp, out, sigma)?,
            norm: GroupNorm::load(
                loader,
                scope,
                ["norm.norm.weight", "norm.norm.bias"],
                out,
                groups,
            )?,
        })
    }

    /// KPConv arguments as in [`KpConv::forward`].
    pub fn forward(
        &self,
        queries: Tensor<2>,
        supports: Tensor<2>,
        feats: Tensor<2>,
        table: Tensor<2, Int>,
    ) -> Tensor<2> {
        let x = self.kpconv.forward(queries, supports, feats, table);
        leaky_relu(self.norm.forward(x), LEAKY_SLOPE)
    }
}

/// `ResidualBlock` (facts §3.2): unary1 → KPConv → norm_conv + LeakyReLU → unary2 (no
/// activation), plus the shortcut (max-pooled over the table when strided, projected when
/// in ≠ out), then LeakyReLU of the sum.
#[derive(Module, Debug)]
pub struct ResidualBlock {
    /// `unary1` (in → out/4, LeakyReLU).
    pub unary1: UnaryBlock,
    /// `KPConv` (out/4 → out/4).
    pub kpconv: KpConv,
    /// `norm_conv.norm`.
    pub norm_conv: GroupNorm,
    /// `unary2` (out/4 → out, no activation).
    pub unary2: UnaryBlock,
    /// `unary_shortcut` (in → out, no activation) when in ≠ out.
    pub shortcut: Option<UnaryBlock>,
    /// Queries are the next-coarser level and the shortcut max-pools.
    pub strided: bool,
}

impl ResidualBlock {
    /// Loads the block of `scope`.
    pub(crate) fn load(
        loader: &Loader<'_>,
        scope: Scope,
        k: usize,
        (inp, out): (usize, usize),
        sigma: f32,
        groups: usize,
        strided: bool,
    ) -> Result<Self> {
        let mid = out / 4;
        let g = Some(groups);
        Ok(ResidualBlock {
            unary1: UnaryBlock::load(loader, scope, unary_names!("unary1."), (inp, mid), g, true)?,
            kpconv: KpConv::load(loader, scope, k, mid, mid, sigma)?,
            norm_conv: GroupNorm::load(
                loader,
                scope,
                ["norm_conv.norm.weight", "norm_conv.norm.bias"],
                mid,
                groups,
            )?,
            unary2: UnaryBlock::load(loader, scope, unary_names!("unary2."), (mid, out), g, false)?,
            shortcut: if inp != out {
                Some(UnaryBlock::load(
                    loader,
                    scope,
                    unary_names!("unary_shortcut."),
                    (inp, out),
                    g,
                    false,
                )?)
            } else {
                None
            },
            strided,
        })
    }

    /// KPConv arguments as in [`KpConv::forward`]; `feats` are the block input (on `supports`).
    pub fn forward(
        &self,
        queries: Tensor<2>,
        supports: Tensor<2>,
        feats: Tensor<2>,
        table: Tensor<2, Int>,
    ) -> Tensor<2> {
        let x = self.unary1.forward(feats.clone());
        let x = self.kpconv.forward(queries, supports, x, table.clone());
        let x = leaky_relu(self.norm_conv.forward(x), LEAKY_SLOPE);
        let x = self.unary2.forward(x);
        let shortcut = if self.strided {
            max_pool(feats, table)
        } else {
            feats
        };
        let shortcut = match &self.shortcut {
            Some(unary) => unary.forward(shortcut),
            None => shortcut,
        };
        leaky_relu(x + shortcut, LEAKY_SLOPE)
    }
}

/// Max over each table row of `feats` with a zero row appended for the padding index, so a row
/// with any padding entry yields `max(·, 0)` (facts §3.2 step 5, §8 item 9).
pub fn max_pool(feats: Tensor<2>, table: Tensor<2, Int>) -> Tensor<2> {
    let [m, h] = table.dims();
    let [_, c] = feats.dims();
    let feats = Tensor::cat(
        vec![feats.clone(), Tensor::zeros([1, c], &feats.device())],
        0,
    );
    feats
        .select(0, table.reshape([m * h]))
        .reshape([m, h, c])
        .max_dim(1)
        .reshape([m, c])
}

/// Nearest upsampling (facts §3.2, §8 item 13): row i = `coarse[table[i, 0]]`, zero when that
/// entry is the padding index.
pub fn nearest_upsample(coarse: Tensor<2>, table: Tensor<2, Int>) -> Tensor<2> {
    let [m, _] = table.dims();
    let [_, c] = coarse.dims();
    let coarse = Tensor::cat(
        vec![coarse.clone(), Tensor::zeros([1, c], &coarse.device())],
        0,
    );
    coarse.select(0, table.slice([0..m, 0..1]).reshape([m]))
}
