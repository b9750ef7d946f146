//! Skeleton Extraction Module parameters (spec §2): the weight MLP
//! `Linear → LayerNorm → ReLU → Linear → LayerNorm → ReLU → Linear`.

use crate::config::ModelConfig;
use crate::error::Result;
use crate::model::layers::{Linear, Norm};
use crate::model::schema::{Scope, TensorSource};

/// `sem.mlp.{0,1,3,4,6}` (PyTorch `nn.Sequential` numbering).
#[derive(Debug, Clone, Copy)]
pub struct SemWeights<'a> {
    /// `sem.mlp.0`: C_c → h1.
    pub fc1: Linear<'a>,
    /// `sem.mlp.1`: LayerNorm(h1).
    pub norm1: Norm<'a>,
    /// `sem.mlp.3`: h1 → h2.
    pub fc2: Linear<'a>,
    /// `sem.mlp.4`: LayerNorm(h2).
    pub norm2: Norm<'a>,
    /// `sem.mlp.6`: h2 → N_s (logits Λ).
    pub fc3: Linear<'a>,
}

impl<'a> SemWeights<'a> {
    /// Requests the SEM tensors of `config` (a skeleton model) from `src`.
    pub fn load(config: &ModelConfig, src: &mut impl TensorSource<'a>) -> Result<Self> {
        let c = config.coarse_channels();
        let [h1, h2] = config.skeleton.mlp_hidden.map(usize::from);
        let ns = config.skeleton.num_skeleton as usize;
        let s = Scope::Sem;
        Ok(SemWeights {
            fc1: Linear::load(src, s, ("mlp.0.weight", "mlp.0.bias"), c, h1)?,
            norm1: Norm::load(src, s, ("mlp.1.weight", "mlp.1.bias"), h1)?,
            fc2: Linear::load(src, s, ("mlp.3.weight", "mlp.3.bias"), h1, h2)?,
            norm2: Norm::load(src, s, ("mlp.4.weight", "mlp.4.bias"), h2)?,
            fc3: Linear::load(src, s, ("mlp.6.weight", "mlp.6.bias"), h2, ns)?,
        })
    }
}
