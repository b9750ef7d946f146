//! The Skeleton Extraction Module (spec §2): convex weights over the superpoints, skeleton
//! points, radii and skeletal features.

use burn::module::Module;
use burn::tensor::Tensor;
use burn::tensor::activation::{relu, softmax};
use speal_core::ModelConfig;
use speal_core::model::schema::Scope;

use super::blocks::{LayerNorm, Linear};
use super::embedding::points_tensor;
use super::{Loader, ReferenceError, Result};

/// SEM weight MLP `sem.mlp.{0,1,3,4,6}`: Linear → LayerNorm → ReLU → Linear → LayerNorm → ReLU
/// → Linear (spec §2). Shared by both clouds.
#[derive(Module, Debug)]
pub struct Sem {
    /// `sem.mlp.0`: C_c → h1.
    pub fc1: Linear,
    /// `sem.mlp.1`: LayerNorm(h1).
    pub norm1: LayerNorm,
    /// `sem.mlp.3`: h1 → h2.
    pub fc2: Linear,
    /// `sem.mlp.4`: LayerNorm(h2).
    pub norm2: LayerNorm,
    /// `sem.mlp.6`: h2 → N_s.
    pub fc3: Linear,
}

/// SEM outputs of one cloud (spec §2).
#[derive(Debug, Clone)]
pub struct SemOutput {
    /// Convex weights W `[n, N_s]` (each column sums to 1).
    pub weights: Tensor<2>,
    /// Skeleton points S = Wᵀ P̂ `[N_s, 3]` (graph kept for the skeleton loss).
    pub points: Tensor<2>,
    /// Radii R = Wᵀ D `[N_s]`, D_i = min_j ‖p̂_i − s_j‖ (graph kept).
    pub radii: Tensor<1>,
    /// Skeletal features F̂_s = W.detach()ᵀ F̂ `[N_s, C_c]` (gradients reach F̂, not SEM).
    pub feats: Tensor<2>,
}

impl Sem {
    /// Loads `sem.mlp.*` of a skeleton model.
    pub(crate) fn load(config: &ModelConfig, loader: &Loader<'_>) -> Result<Self> {
        let c = config.coarse_channels();
        let [h1, h2] = config.skeleton.mlp_hidden.map(usize::from);
        let ns = config.skeleton.num_skeleton as usize;
        let s = Scope::Sem;
        Ok(Sem {
            fc1: Linear::load(loader, s, ("mlp.0.weight", "mlp.0.bias"), c, h1)?,
            norm1: LayerNorm::load(loader, s, ("mlp.1.weight", "mlp.1.bias"), h1)?,
            fc2: Linear::load(loader, s, ("mlp.3.weight", "mlp.3.bias"), h1, h2)?,
            norm2: LayerNorm::load(loader, s, ("mlp.4.weight", "mlp.4.bias"), h2)?,
            fc3: Linear::load(loader, s, ("mlp.6.weight", "mlp.6.bias"), h2, ns)?,
        })
    }

    /// Skeleton points N_s.
    pub fn num_skeleton(&self) -> usize {
        self.fc3.bias.dims()[0]
    }

    /// Runs SEM on superpoints `points` (n) with coarse features `feats` `[n, C_c]` (spec §2).
    /// The MLP sees `feats.detach()`. Errors when n < N_s or the shapes disagree.
    pub fn forward(&self, points: &[[f32; 3]], feats: Tensor<2>) -> Result<SemOutput> {
        let [n, c] = feats.dims();
        let ns = self.num_skeleton();
        let c_in = self.fc1.weight.dims()[1];
        if points.len() != n || c != c_in {
            return Err(ReferenceError::Input(format!(
                "SEM: {} points with features {n}×{c}, expected {}×{c_in}",
                points.len(),
                points.len()
            )));
        }
        if n < ns {
            return Err(ReferenceError::Input(format!(
                "SEM: {n} superpoints, fewer than N_s = {ns} skeleton points"
            )));
        }
        let x = relu(self.norm1.forward(self.fc1.forward(feats.clone().detach())));
        let x = relu(self.norm2.forward(self.fc2.forward(x)));
        let logits = self.fc3.forward(x);
        let weights = softmax(logits, 0);
        let p = points_tensor(points, &feats.device());
        let wt = weights.clone().transpose();
        let skeleton = wt.clone().matmul(p.clone());
        let skel_feats = weights.clone().detach().transpose().matmul(feats);
        // D_i = min_j ‖p̂_i − s_j‖ by direct differences; the sqrt after the min gives the same
        // value, and the clamp (below 1e-24, i.e. D < 1e-12) keeps its gradient finite when a
        // skeleton point sits exactly on a superpoint.
        let diff = p.reshape([n, 1, 3]) - skeleton.clone().reshape([1, ns, 3]);
        let nearest = diff
            .square()
            .sum_dim(2)
            .reshape([n, ns])
            .min_dim(1)
            .clamp_min(1e-24)
            .sqrt();
        let radii = wt.matmul(nearest).reshape([ns]);
        Ok(SemOutput {
            weights,
            points: skeleton,
            radii,
            feats: skel_feats,
        })
    }
}
