//! The KPConv-FPN forward pass over a pyramid, in workspace memory (facts §3.2–3.4).

use crate::backbone::ops::{
    self, KpConvArgs, KpScratch, WeightLayout, group_norm, leaky_relu, linear, max_pool,
};
use crate::backbone::params::{BackboneWeights, EncoderBlock, ResidualBlock, Unary};
use crate::backbone::plan::{self, decoder_out};
use crate::config::ModelConfig;
use crate::error::{Error, Resource, Result};
use crate::model::schema::Scope;
use crate::pyramid::{PyramidView, Table};
use crate::workspace::{Capacity, Carver};

/// Backbone outputs, borrowed from the workspace.
#[derive(Debug)]
pub struct BackboneOutput<'w> {
    /// Fine features (level 1, `output_dim` wide), stacked ref then src.
    pub feats_f: &'w [f32],
    /// Coarse features (level L−1, `coarse_channels()` wide), stacked ref then src.
    pub feats_c: &'w [f32],
}

/// Working buffers, carved once.
struct Buffers<'w> {
    block_b: &'w mut [f32],
    mid_a: &'w mut [f32],
    mid_b: &'w mut [f32],
    gathered: &'w mut [f32],
    row_sums: &'w mut [f32],
    stats: &'w mut [f64],
    widen: &'w mut [f32],
}

fn check_capacity(config: &ModelConfig, cap: &Capacity, pyr: &PyramidView<'_>) -> Result<()> {
    let l = config.num_stages();
    if pyr.levels.len() != l
        || pyr.neighbors.len() != l
        || pyr.subsampling.len() + 1 < l
        || pyr.upsampling.len() + 1 < l
    {
        return Err(Error::Internal);
    }
    for (s, lv) in pyr.levels.iter().enumerate() {
        let most = lv.n_ref.max(lv.n_src()) as u64;
        let capacity = cap.level(s) as u64;
        if most > capacity {
            let what = if s == 0 {
                Resource::InputPoints
            } else {
                Resource::LevelPoints(s as u8)
            };
            return Err(Error::CapacityExceeded {
                what,
                needed: most,
                capacity,
            });
        }
    }
    Ok(())
}

fn table_fits(t: &Table<'_>, queries: usize, supports: usize) -> Result<()> {
    let ok = t.rows() == queries
        && t.pad as usize == supports
        && t.indices.iter().all(|&i| (i as usize) <= supports);
    ok.then_some(()).ok_or(Error::Internal)
}

/// The backbone's two output regions ([`plan::output_region`]), still writable.
#[derive(Debug)]
pub struct OutputRegions<'w> {
    fine: &'w mut [f32],
    coarse: &'w mut [f32],
}

/// Takes the two output regions, in the order of [`plan::output_region`].
pub fn carve_outputs<'w>(
    config: &ModelConfig,
    cap: &Capacity,
    carver: &mut Carver<'w>,
) -> Result<OutputRegions<'w>> {
    let elems = |i: usize| {
        plan::output_region(config, cap, i)
            .map(|r| r.bytes / 4)
            .ok_or(Error::Internal)
    };
    Ok(OutputRegions {
        fine: carver.take(elems(0)?)?,
        coarse: carver.take(elems(1)?)?,
    })
}

/// Runs the backbone on `pyr` with all-ones input features; `observe` sees every block output
/// (`Scope::Encoder`/`Scope::Decoder`, rows × width). [`carve_outputs`] then [`forward_into`]
/// with the same carver.
pub fn forward<'w>(
    config: &ModelConfig,
    cap: &Capacity,
    weights: &BackboneWeights<'_>,
    pyr: &PyramidView<'_>,
    carver: &mut Carver<'w>,
    observe: impl FnMut(Scope, &[f32], usize),
) -> Result<BackboneOutput<'w>> {
    let outputs = carve_outputs(config, cap, carver)?;
    forward_into(config, cap, weights, pyr, outputs, carver, observe)
}

/// The backbone into `outputs` (from [`carve_outputs`]), with the working regions taken from
/// `scratch` ([`plan::region`]); they are dead when this returns.
pub fn forward_into<'w>(
    config: &ModelConfig,
    cap: &Capacity,
    weights: &BackboneWeights<'_>,
    pyr: &PyramidView<'_>,
    outputs: OutputRegions<'w>,
    scratch: &mut Carver<'_>,
    mut observe: impl FnMut(Scope, &[f32], usize),
) -> Result<BackboneOutput<'w>> {
    check_capacity(config, cap, pyr)?;
    let l = config.num_stages();
    for s in 0..l {
        let n = pyr.levels[s].points.len();
        table_fits(&pyr.neighbors[s], n, n)?;
        if s + 1 < l {
            table_fits(&pyr.subsampling[s], pyr.levels[s + 1].points.len(), n)?;
            if s > 0 {
                table_fits(&pyr.upsampling[s], n, pyr.levels[s + 1].points.len())?;
            }
        }
    }
    let elems = |i: usize, size: usize| -> Result<usize> {
        plan::region(config, cap, i)
            .map(|r| r.bytes / size)
            .ok_or(Error::Internal)
    };
    let OutputRegions { fine, coarse } = outputs;
    let fine_rows = pyr.levels[1].points.len() * decoder_out(config, 1);
    let coarse_rows = pyr.levels[l - 1].points.len() * config.coarse_channels();
    if fine.len() < fine_rows || coarse.len() < coarse_rows {
        return Err(Error::Internal);
    }
    let carver = scratch;
    let n0 = pyr.levels[0].points.len();
    let input_dim = config.backbone.input_dim as usize;
    let input = carver.take::<f32>(elems(0, 4)?)?;
    let input = &mut input[..n0 * input_dim];
    input.fill(1.0);
    let mut features: heapless::Vec<&mut [f32], { crate::config::MAX_STAGES }> =
        heapless::Vec::new();
    let mut next = 1;
    let shared = plan::level2_shares_level0(config);
    {
        let (mut fine, mut coarse) = (Some(&mut *fine), Some(&mut *coarse));
        for s in 0..l {
            let buf: &mut [f32] = if s == 1 {
                fine.take().ok_or(Error::Internal)?
            } else if s == l - 1 {
                coarse.take().ok_or(Error::Internal)?
            } else if s == 2 && shared {
                // Moved over from level 0 when level 2 starts.
                &mut []
            } else {
                next += 1;
                carver.take::<f32>(elems(next - 1, 4)?)?
            };
            features.push(buf).map_err(|_| Error::Internal)?;
        }
    }
    let block_a = carver.take::<f32>(elems(next, 4)?)?;
    let mut b = Buffers {
        block_b: carver.take(elems(next + 1, 4)?)?,
        mid_a: carver.take(elems(next + 2, 4)?)?,
        mid_b: carver.take(elems(next + 3, 4)?)?,
        gathered: carver.take(elems(next + 4, 4)?)?,
        row_sums: carver.take(elems(next + 5, 4)?)?,
        stats: carver.take(elems(next + 6, 8)?)?,
        widen: carver.take(elems(next + 7, 4)?)?,
    };

    // Encoder.
    for s in 0..l {
        let blocks = &weights.encoder[s];
        let nq = pyr.levels[s].points.len();
        let c = config.stage_channels(s);
        let scope = |b: usize| Scope::Encoder {
            stage: s as u8,
            block: b as u8,
        };
        if s == 0 {
            let (EncoderBlock::Conv(conv), EncoderBlock::Residual(res)) = (&blocks[0], &blocks[1])
            else {
                return Err(Error::Internal);
            };
            let init = config.backbone.init_dim as usize;
            let lv = &pyr.levels[0];
            let args = KpConvArgs {
                queries: lv.points,
                supports: lv.points,
                table: &pyr.neighbors[0],
                kernel_points: &conv.kpconv.kernel_points,
                weights: &conv.kpconv.weights,
                bias: &conv.kpconv.bias,
                sigma: config.sigma(0),
                c_in: input_dim,
                c_out: init,
            };
            let out = &mut block_a[..nq * init];
            ops::kpconv(&args, input, out, &mut b.kp_scratch())?;
            let groups = config.backbone.group_norm as usize;
            group_norm(
                out,
                init,
                groups,
                &conv.norm.weight,
                &conv.norm.bias,
                b.stats,
            )?;
            leaky_relu(out);
            observe(scope(0), out, init);
            let dst = &mut features[0][..nq * c];
            b.residual(config, res, pyr, 0, out, init, c, dst)?;
            observe(scope(1), dst, c);
        } else {
            if s == 2 && shared {
                // f_0 was last read by level 1's strided block.
                features[2] = core::mem::take(&mut features[0]);
            }
            let cp = config.stage_channels(s - 1);
            let np = pyr.levels[s - 1].points.len();
            let [
                EncoderBlock::Residual(r0),
                EncoderBlock::Residual(r1),
                EncoderBlock::Residual(r2),
            ] = &blocks[..]
            else {
                return Err(Error::Internal);
            };
            let (done, rest) = features.split_at_mut(s);
            let prev = &done[s - 1][..np * cp];
            let cur = &mut rest[0][..nq * c];
            let a = &mut block_a[..nq * cp];
            b.residual(config, r0, pyr, s, prev, cp, cp, a)?;
            observe(scope(0), a, cp);
            b.residual(config, r1, pyr, s, a, cp, c, cur)?;
            observe(scope(1), cur, c);
            let a = &mut block_a[..nq * c];
            b.residual(config, r2, pyr, s, cur, c, c, a)?;
            cur.copy_from_slice(a);
            observe(scope(2), cur, c);
        }
    }

    // Decoder: latent_s = Unary([up(latent_{s+1}) ‖ f_s]) for s = L−2 … 1 (facts §3.3), each
    // computed in `block_a` and written over f_s, which nothing reads again.
    for (di, s) in (1..l - 1).rev().enumerate() {
        let u: &Unary<'_> = weights.decoder.get(di).ok_or(Error::Internal)?;
        let nq = pyr.levels[s].points.len();
        let nc = pyr.levels[s + 1].points.len();
        // The coarser input is f_{L−1} or the previous decoder output; both are c_{s+1} wide.
        let c_up = config.stage_channels(s + 1);
        let c_skip = config.stage_channels(s);
        let out = decoder_out(config, s);
        let k_total = c_up + c_skip;
        // Z = up-part of the weight applied at the coarse level, then gathered (exact).
        let z = b.block_b.get_mut(..nc * out).ok_or(Error::Internal)?;
        ops::matmul_weight(
            &features[s + 1][..nc * c_up],
            nc,
            c_up,
            &u.mlp.weight,
            WeightLayout::NxK {
                col0: 0,
                ld: k_total,
            },
            out,
            z,
            out,
            false,
            b.widen,
        )?;
        let y = &mut block_a[..nq * out];
        ops::matmul_weight(
            &features[s][..nq * c_skip],
            nq,
            c_skip,
            &u.mlp.weight,
            WeightLayout::NxK {
                col0: c_up,
                ld: k_total,
            },
            out,
            y,
            out,
            false,
            b.widen,
        )?;
        let up = &pyr.upsampling[s];
        for (i, row) in y.chunks_exact_mut(out).enumerate() {
            let n = up.row(i).first().copied().unwrap_or(up.pad);
            if n != up.pad {
                let zr = z
                    .get(n as usize * out..(n as usize + 1) * out)
                    .ok_or(Error::Internal)?;
                for (v, &zv) in row.iter_mut().zip(zr) {
                    *v += zv;
                }
            }
        }
        ops::add_bias(y, out, &u.mlp.bias)?;
        if let Some(norm) = &u.norm {
            group_norm(
                y,
                out,
                config.backbone.group_norm as usize,
                &norm.weight,
                &norm.bias,
                b.stats,
            )?;
            leaky_relu(y);
        }
        observe(Scope::Decoder { stage: s as u8 }, y, out);
        features[s]
            .get_mut(..nq * out)
            .ok_or(Error::Internal)?
            .copy_from_slice(y);
    }
    drop(features);
    let (fine, coarse): (&'w [f32], &'w [f32]) = (fine, coarse);
    Ok(BackboneOutput {
        feats_f: &fine[..fine_rows],
        feats_c: &coarse[..coarse_rows],
    })
}

impl Buffers<'_> {
    /// The KPConv scratch views of the buffers.
    fn kp_scratch(&mut self) -> KpScratch<'_> {
        KpScratch {
            gathered: self.gathered,
            row_sums: self.row_sums,
            widen: self.widen,
        }
    }

    /// One ResidualBlock (facts §3.2) from `x` (support rows × `c_in`) to `dst` (query rows × `c_out`).
    #[allow(clippy::too_many_arguments)]
    fn residual(
        &mut self,
        config: &ModelConfig,
        w: &ResidualBlock<'_>,
        pyr: &PyramidView<'_>,
        s: usize,
        x: &[f32],
        c_in: usize,
        c_out: usize,
        dst: &mut [f32],
    ) -> Result<()> {
        let Buffers {
            block_b,
            mid_a,
            mid_b,
            gathered,
            row_sums,
            stats,
            widen,
        } = self;
        let (gathered, row_sums, stats): (&mut [f32], &mut [f32], &mut [f64]) =
            (gathered, row_sums, stats);
        let groups = config.backbone.group_norm as usize;
        let mid = c_out / 4;
        let (sup_level, table, radius_stage) = if w.strided {
            (s - 1, &pyr.subsampling[s - 1], s - 1)
        } else {
            (s, &pyr.neighbors[s], s)
        };
        let supports = pyr.levels[sup_level].points;
        let queries = pyr.levels[s].points;
        let (ns, nq) = (supports.len(), queries.len());
        // unary1 on the supports.
        let u1 = &mut mid_a[..ns * mid];
        linear(
            x,
            ns,
            c_in,
            &w.unary1.mlp.weight,
            &w.unary1.mlp.bias,
            mid,
            u1,
            widen,
        )?;
        if let Some(n) = &w.unary1.norm {
            group_norm(u1, mid, groups, &n.weight, &n.bias, stats)?;
        }
        leaky_relu(u1);
        // KPConv supports → queries, then norm_conv + LeakyReLU.
        let kp = &mut mid_b[..nq * mid];
        let args = KpConvArgs {
            queries,
            supports,
            table,
            kernel_points: &w.kpconv.kernel_points,
            weights: &w.kpconv.weights,
            bias: &w.kpconv.bias,
            sigma: config.sigma(radius_stage),
            c_in: mid,
            c_out: mid,
        };
        let mut scratch = KpScratch {
            gathered,
            row_sums,
            widen,
        };
        ops::kpconv(&args, u1, kp, &mut scratch)?;
        group_norm(
            kp,
            mid,
            groups,
            &w.norm_conv.weight,
            &w.norm_conv.bias,
            stats,
        )?;
        leaky_relu(kp);
        // unary2 (no activation).
        let y = &mut dst[..nq * c_out];
        linear(
            kp,
            nq,
            mid,
            &w.unary2.mlp.weight,
            &w.unary2.mlp.bias,
            c_out,
            y,
            widen,
        )?;
        if let Some(n) = &w.unary2.norm {
            group_norm(y, c_out, groups, &n.weight, &n.bias, stats)?;
        }
        // Shortcut: max-pool (strided) or identity, then the projection when widths differ.
        let sc: &[f32] = match (&w.shortcut, w.strided) {
            (None, true) => {
                let sc = &mut block_b[..nq * c_in];
                max_pool(x, c_in, table, sc)?;
                sc
            }
            (None, false) => &x[..nq * c_in],
            (Some(u), false) => {
                let sc = &mut block_b[..nq * c_out];
                linear(
                    &x[..nq * c_in],
                    nq,
                    c_in,
                    &u.mlp.weight,
                    &u.mlp.bias,
                    c_out,
                    sc,
                    widen,
                )?;
                if let Some(n) = &u.norm {
                    group_norm(sc, c_out, groups, &n.weight, &n.bias, stats)?;
                }
                sc
            }
            // The layout family has no strided block that changes width (facts §3.3).
            (Some(_), true) => return Err(Error::Internal),
        };
        if sc.len() != y.len() {
            return Err(Error::Internal);
        }
        for (v, &s) in y.iter_mut().zip(sc) {
            *v += s;
        }
        leaky_relu(y);
        Ok(())
    }
}
