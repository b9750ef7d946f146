//! The KPConv-FPN backbone for any layout a [`ModelConfig`] describes (facts §3.3–3.4,
//! generalised to `num_stages` stages).

use burn::module::Module;
use burn::tensor::Tensor;
use speal_core::ModelConfig;
use speal_core::model::schema::Scope;

use super::blocks::{ConvBlock, ResidualBlock, UnaryBlock, nearest_upsample, unary_names};
use super::pyramid::PyramidTensors;
use super::{Loader, ReferenceError, Result};
use speal_exporter::import::StateDict;

/// The backbone: `encoder1_1` (ConvBlock), the residual blocks per stage and the decoder.
#[derive(Module, Debug)]
pub struct Backbone {
    /// `encoder1_1`.
    pub encoder1_1: ConvBlock,
    /// `encoder[0]` = [`encoder1_2`]; `encoder[s]` = [`encoder{s+1}_1` (strided), `_2`, `_3`].
    pub encoder: Vec<Vec<ResidualBlock>>,
    /// `decoder{L−1}` … `decoder2`, in forward order; `decoder[i]` outputs level `L−2−i`
    /// (`decoder2` is a `LastUnaryBlock`).
    pub decoder: Vec<UnaryBlock>,
}

/// Outputs of [`Backbone::forward`], stacked ref-then-src rows.
#[derive(Debug, Clone)]
pub struct BackboneOutput {
    /// Fine features: level 1, `backbone.output_dim` channels (`decoder2`).
    pub fine: Tensor<2>,
    /// Coarse features: level L−1, `coarse_channels()` (the last encoder block).
    pub coarse: Tensor<2>,
    /// Every block's output in forward order, by official module name (`encoder1_1`, …,
    /// `decoder2`).
    pub blocks: Vec<(String, Tensor<2>)>,
}

impl BackboneOutput {
    /// The output of block `name`.
    pub fn block(&self, name: &str) -> Option<&Tensor<2>> {
        self.blocks.iter().find(|(n, _)| n == name).map(|(_, t)| t)
    }
}

/// Official name of residual block `i` of stage `s` (`encoder[s][i]`).
fn encoder_name(s: usize, i: usize) -> String {
    let block = if s == 0 { i + 2 } else { i + 1 };
    format!("encoder{}_{block}", s + 1)
}

impl Backbone {
    /// Loads every backbone tensor of `config` from `state` onto `device`, strictly: a missing or
    /// mis-shaped key is an error naming it. Parameters land on `device` (trainable there when it
    /// is an autodiff device).
    pub fn load(
        config: &ModelConfig,
        state: &StateDict,
        device: &burn::tensor::Device,
    ) -> Result<Self> {
        config.validate().map_err(ReferenceError::Config)?;
        let loader = Loader { state, device };
        let l = config.num_stages();
        let b = &config.backbone;
        let (k, groups) = (b.kernel_size as usize, b.group_norm as usize);
        let enc = |stage: usize, block: u8| Scope::Encoder {
            stage: stage as u8,
            block,
        };
        let init = b.init_dim as usize;
        let encoder1_1 = ConvBlock::load(
            &loader,
            enc(0, 0),
            k,
            (b.input_dim as usize, init),
            config.sigma(0),
            groups,
        )?;
        let mut encoder = Vec::with_capacity(l);
        for s in 0..l {
            let out = config.stage_channels(s);
            let sigma = config.sigma(s);
            let blocks = if s == 0 {
                vec![ResidualBlock::load(
                    &loader,
                    enc(0, 1),
                    k,
                    (init, out),
                    sigma,
                    groups,
                    false,
                )?]
            } else {
                let inp = config.stage_channels(s - 1);
                // The strided block convolves with the finer level's σ (facts §2 table, §8 item 17).
                let fine_sigma = config.sigma(s - 1);
                vec![
                    ResidualBlock::load(
                        &loader,
                        enc(s, 0),
                        k,
                        (inp, inp),
                        fine_sigma,
                        groups,
                        true,
                    )?,
                    ResidualBlock::load(&loader, enc(s, 1), k, (inp, out), sigma, groups, false)?,
                    ResidualBlock::load(&loader, enc(s, 2), k, (out, out), sigma, groups, false)?,
                ]
            };
            encoder.push(blocks);
        }
        let mut decoder = Vec::with_capacity(l - 2);
        for s in (1..l - 1).rev() {
            let scope = Scope::Decoder { stage: s as u8 };
            let inp = config.stage_channels(s + 1) + config.stage_channels(s);
            let last = s == 1;
            let unary = if last {
                UnaryBlock::load(
                    &loader,
                    scope,
                    unary_names!(""),
                    (inp, b.output_dim as usize),
                    None,
                    false,
                )?
            } else {
                let out = config.stage_channels(s);
                UnaryBlock::load(
                    &loader,
                    scope,
                    unary_names!(""),
                    (inp, out),
                    Some(groups),
                    true,
                )?
            };
            decoder.push(unary);
        }
        Ok(Backbone {
            encoder1_1,
            encoder,
            decoder,
        })
    }

    /// Number of pyramid stages.
    pub fn num_stages(&self) -> usize {
        self.encoder.len()
    }

    /// Runs the backbone on stacked input features `[N_0, input_dim]` (all ones for the official
    /// models). The pyramid must have [`Backbone::num_stages`] levels.
    ///
    /// Block calls as in facts §3.3; the decoder concatenates `[upsampled coarser, skip]`
    /// (facts §8 item 12).
    pub fn forward(&self, feats: Tensor<2>, pyramid: &PyramidTensors) -> BackboneOutput {
        let l = self.num_stages();
        assert_eq!(pyramid.num_levels(), l, "pyramid levels vs backbone stages");
        let p = &pyramid.points;
        let mut blocks = Vec::with_capacity(3 * l);
        let mut x = self.encoder1_1.forward(
            p[0].clone(),
            p[0].clone(),
            feats,
            pyramid.neighbors[0].clone(),
        );
        blocks.push(("encoder1_1".to_owned(), x.clone()));
        let mut stage_out = Vec::with_capacity(l);
        for (s, stage) in self.encoder.iter().enumerate() {
            for (i, block) in stage.iter().enumerate() {
                x = if block.strided {
                    let table = pyramid.subsampling[s - 1].clone();
                    block.forward(p[s].clone(), p[s - 1].clone(), x, table)
                } else {
                    let table = pyramid.neighbors[s].clone();
                    block.forward(p[s].clone(), p[s].clone(), x, table)
                };
                blocks.push((encoder_name(s, i), x.clone()));
            }
            stage_out.push(x.clone());
        }
        let coarse = x;
        let mut latent = coarse.clone();
        for (i, unary) in self.decoder.iter().enumerate() {
            let s = l - 2 - i;
            let table = pyramid.upsampling[s]
                .clone()
                .expect("the decoder needs upsampling tables 1..L−1");
            let up = nearest_upsample(latent, table);
            latent = unary.forward(Tensor::cat(vec![up, stage_out[s].clone()], 1));
            blocks.push((format!("decoder{}", s + 1), latent.clone()));
        }
        BackboneOutput {
            fine: latent,
            coarse,
            blocks,
        }
    }
}
