//! End-to-end reference registration (spec §1): pyramid → backbone → SEM → transformer →
//! matching → registration, the std counterpart of `speal_core::register`.

use burn::tensor::{Device, Tensor};
use speal_core::ModelConfig;
use speal_core::input::Point;
use speal_core::pyramid::PyramidView;
use speal_core::workspace::{Capacity, Carver};

use super::backbone::Backbone;
use super::matching::{self, Hybrid, MatchCloud, Matching};
use super::pyramid::PyramidTensors;
use super::registration::{self, FineCloud, Registration, Transform};
use super::select::read_f32;
use super::transformer::{CoarseHead, CoarseOutput};
use super::{ReferenceError, Result};
use speal_exporter::import::StateDict;

/// The reference network: backbone, SEM and transformer, and the dustbin score α.
#[derive(Debug)]
pub struct Reference {
    /// The model configuration.
    pub config: ModelConfig,
    /// The KPConv-FPN backbone.
    pub backbone: Backbone,
    /// SEM (skeleton models) and the transformer.
    pub head: CoarseHead,
    /// `optimal_transport.alpha` (facts §5.4).
    pub alpha: f32,
    /// The device everything runs on.
    pub device: Device,
}

/// Backbone outputs of one cloud (facts §5.1).
#[derive(Debug, Clone)]
pub struct BackboneCloud {
    /// Superpoints (coarsest level).
    pub nodes: Vec<Point>,
    /// Fine points (level 1).
    pub fine: Vec<Point>,
    /// Raw fine features `[N_f, backbone.output_dim]`.
    pub feats_f: Tensor<2>,
    /// Coarse features `[n, C_c]`.
    pub feats_c: Tensor<2>,
}

/// Per-cloud results of [`Reference::register`].
#[derive(Debug, Clone, PartialEq)]
pub struct CloudOutput {
    /// Superpoints.
    pub nodes: Vec<Point>,
    /// Fine points.
    pub fine: Vec<Point>,
    /// L2-normalised superpoint features `H` (`nodes × output_dim`).
    pub feats_c: Vec<f32>,
    /// Raw fine features (`fine × backbone.output_dim`).
    pub feats_f: Vec<f32>,
    /// Skeleton points (empty without a skeleton branch).
    pub skeleton_points: Vec<Point>,
    /// Skeleton radii.
    pub skeleton_radii: Vec<f32>,
    /// L2-normalised skeletal features `H_s` (`N_s × output_dim`).
    pub skeleton_feats: Vec<f32>,
}

/// What [`Reference::register`] returns (spec §1 item 8) with every stage's results.
#[derive(Debug, Clone, PartialEq)]
pub struct RegisterOutput {
    /// The transform mapping src into ref.
    pub transform: Transform,
    /// Inliers of the winning hypothesis.
    pub inliers: u32,
    /// The registration stage: dense correspondences with scores, hypotheses, refinements.
    pub registration: Registration,
    /// The matching stage: partitions, selections, spectral denoising, hybrid set.
    pub matching: Matching,
    /// `[ref, src]`.
    pub clouds: [CloudOutput; 2],
}

impl RegisterOutput {
    /// The hybrid coarse correspondences with their kinds.
    pub fn coarse(&self) -> &Hybrid {
        &self.matching.hybrid
    }
}

/// `optimal_transport.alpha` from a state dict: one finite value.
fn alpha(state: &StateDict) -> Result<f32> {
    let key = "optimal_transport.alpha";
    let t = state
        .get(key)
        .ok_or_else(|| ReferenceError::Missing(key.into()))?;
    match t.values.as_slice() {
        [a] if t.numel() == 1 && a.is_finite() => Ok(*a),
        _ => Err(ReferenceError::Shape {
            key: key.into(),
            expected: Vec::new(),
            found: t.shape.clone(),
        }),
    }
}

impl Reference {
    /// Loads every tensor of `config` strictly from `state` onto `device` (use the plain
    /// device: inference on the autodiff device keeps its graph alive).
    pub fn load(config: &ModelConfig, state: &StateDict, device: &Device) -> Result<Self> {
        Ok(Reference {
            config: *config,
            backbone: Backbone::load(config, state, device)?,
            head: CoarseHead::load(config, state, device)?,
            alpha: alpha(state)?,
            device: device.clone(),
        })
    }

    /// The backbone on a pyramid (all-ones input features), split into `[ref, src]`.
    pub fn backbone_features(&self, pyramid: &PyramidView<'_>) -> Result<[BackboneCloud; 2]> {
        let l = self.config.num_stages();
        if pyramid.levels.len() != l {
            return Err(ReferenceError::Pyramid(format!(
                "{} levels for {l} stages",
                pyramid.levels.len()
            )));
        }
        let tensors = PyramidTensors::from_view(pyramid, &self.device)?;
        let n0 = pyramid.levels[0].points.len();
        let ones = Tensor::<2>::ones([n0, self.config.backbone.input_dim as usize], &self.device);
        let out = self.backbone.forward(ones, &tensors);
        let split = |level: usize, feats: &Tensor<2>| {
            let lv = pyramid.levels[level];
            let [rows, c] = feats.dims();
            let (nr, ns) = (lv.n_ref, rows - lv.n_ref);
            let (pr, ps) = lv.points.split_at(lv.n_ref);
            [
                (pr.to_vec(), feats.clone().narrow(0, 0, nr).reshape([nr, c])),
                (
                    ps.to_vec(),
                    feats.clone().narrow(0, nr, ns).reshape([ns, c]),
                ),
            ]
        };
        let [(fr, ffr), (fs, ffs)] = split(1, &out.fine);
        let [(nr, fcr), (ns, fcs)] = split(l - 1, &out.coarse);
        Ok([
            BackboneCloud {
                nodes: nr,
                fine: fr,
                feats_f: ffr,
                feats_c: fcr,
            },
            BackboneCloud {
                nodes: ns,
                fine: fs,
                feats_f: ffs,
                feats_c: fcs,
            },
        ])
    }

    /// SEM and the transformer on the backbone outputs (spec §1 steps 3–4).
    pub fn coarse(&self, clouds: &[BackboneCloud; 2]) -> Result<CoarseOutput> {
        let [r, s] = clouds;
        self.head
            .forward(&r.nodes, r.feats_c.clone(), &s.nodes, s.feats_c.clone())
    }

    /// Matching and registration (spec §1 steps 5–7) from the backbone and coarse outputs.
    /// The skeleton points are the transformer's token positions after the superpoints.
    pub fn finish(
        &self,
        clouds: &[BackboneCloud; 2],
        coarse: &CoarseOutput,
    ) -> Result<RegisterOutput> {
        let sides = [&coarse.ref_, &coarse.src];
        let mut outputs = Vec::with_capacity(2);
        let mut inputs = Vec::with_capacity(2);
        for (b, c) in clouds.iter().zip(sides) {
            let n = b.nodes.len();
            let [l, _] = c.feats.dims();
            if c.tokens.len() != l || l < n || c.tokens[..n] != b.nodes[..] {
                return Err(ReferenceError::Input(format!(
                    "{l} coarse tokens do not start with the {n} superpoints"
                )));
            }
            let skeleton = &c.tokens[n..];
            let h = c.feats.clone().narrow(0, 0, n);
            let hs = (l > n).then(|| c.feats.clone().narrow(0, n, l - n));
            let radii = match &c.skeleton {
                Some(s) => read_f32(s.radii.clone(), "skeleton radii")?,
                None => Vec::new(),
            };
            outputs.push(CloudOutput {
                nodes: b.nodes.clone(),
                fine: b.fine.clone(),
                feats_c: read_f32(h.clone(), "superpoint features")?,
                feats_f: read_f32(b.feats_f.clone(), "fine features")?,
                skeleton_points: skeleton.to_vec(),
                skeleton_radii: radii,
                skeleton_feats: match &hs {
                    Some(t) => read_f32(t.clone(), "skeletal features")?,
                    None => Vec::new(),
                },
            });
            inputs.push(MatchCloud {
                fine: &b.fine,
                nodes: &b.nodes,
                feats: h,
                skeleton,
                skeleton_feats: hs,
            });
        }
        let (Ok(inputs), Ok([r, s])) = (
            <[MatchCloud<'_>; 2]>::try_from(inputs),
            <[CloudOutput; 2]>::try_from(outputs),
        ) else {
            return Err(ReferenceError::Input("two clouds expected".into()));
        };
        let m = matching::match_coarse(&self.config, inputs)?;
        let fine = clouds.each_ref().map(|b| FineCloud {
            points: &b.fine,
            feats: b.feats_f.clone(),
        });
        let reg = registration::register(
            &self.config,
            self.alpha,
            fine,
            &m.hybrid.ref_patches,
            &m.hybrid.src_patches,
        )?;
        Ok(RegisterOutput {
            transform: reg.transform,
            inliers: reg.inliers,
            registration: reg,
            matching: m,
            clouds: [r, s],
        })
    }

    /// Registers on a given pyramid (ref rows first at every level).
    pub fn register_pyramid(&self, pyramid: &PyramidView<'_>) -> Result<RegisterOutput> {
        let clouds = self.backbone_features(pyramid)?;
        let coarse = self.coarse(&clouds)?;
        self.finish(&clouds, &coarse)
    }

    /// Registers `src` to `ref_points` (spec §1): the pyramid is built by the engine's
    /// deterministic builder (facts §1.4–1.6, the data preparation both sides share), the
    /// rest runs here.
    pub fn register(&self, src: &[Point], ref_points: &[Point]) -> Result<RegisterOutput> {
        let cap = Capacity::for_points(ref_points.len().max(src.len()).max(1) as u32);
        let bytes = speal_core::pyramid::build::bytes(&self.config, &cap);
        let mut arena = vec![0u64; bytes / 8 + 1];
        let mut carver =
            Carver::new(bytemuck::cast_slice_mut(&mut arena)).map_err(ReferenceError::Build)?;
        let pyramid = speal_core::pyramid::build(&self.config, &cap, &mut carver, ref_points, src)
            .map_err(ReferenceError::Build)?;
        self.register_pyramid(&pyramid)
    }
}
