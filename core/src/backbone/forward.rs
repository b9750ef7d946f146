//! The KPConv-FPN forward pass over a pyramid, in planned workspace memory (facts §3.2–3.4).
//!
//! Every buffer comes from the static plan of [`layout`]: each operation asks for the buffers
//! it reads and writes at its step, and the plan guarantees that buffers live at one step never
//! overlap. Where the tables are not given, each level's tables are built at the start of that
//! level (facts §1.6) and die with it; the decoder reads only the nearest coarser point of each
//! point (column 0 of `upsampling[s]`, facts §3.3), so only that column is built.

use crate::arena::{Capacity, Carver};
use crate::backbone::layout::{
    self, Kind, Plan, Steps, block_step, decoder_step, head_step, level_step, typed,
};
use crate::backbone::ops::{
    self, KpConvArgs, KpScratch, WeightLayout, group_norm, leaky_relu, linear, max_pool,
};
use crate::backbone::params::{BackboneWeights, EncoderBlock, ResidualBlock, Unary};
use crate::backbone::plan::decoder_out;
use crate::config::{MAX_STAGES, ModelConfig};
use crate::error::{Error, Resource, Result};
use crate::input::Point;
use crate::model::schema::Scope;
use crate::pyramid::radius::{RadiusScratch, radius_table_in};
use crate::pyramid::{Level, PyramidView, Table};

/// Backbone outputs, borrowed from the workspace.
#[derive(Debug)]
pub struct BackboneOutput<'w> {
    /// Fine features (level 1, `output_dim` wide), stacked ref then src.
    pub feats_f: &'w [f32],
    /// Coarse features (level L−1, `coarse_channels()` wide), stacked ref then src.
    pub feats_c: &'w [f32],
}

fn check_capacity(config: &ModelConfig, cap: &Capacity, levels: &[Level<'_>]) -> Result<()> {
    if levels.len() != config.num_stages() {
        return Err(Error::Internal);
    }
    for (s, lv) in levels.iter().enumerate() {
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
        && t.indices.iter().all(|i| (i as usize) <= supports);
    ok.then_some(()).ok_or(Error::Internal)
}

fn check_given(config: &ModelConfig, pyr: &PyramidView<'_>) -> Result<()> {
    let l = config.num_stages();
    if pyr.neighbors.len() != l || pyr.subsampling.len() + 1 < l || pyr.upsampling.len() + 1 < l {
        return Err(Error::Internal);
    }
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
    Ok(())
}

/// The plan of the standalone [`forward`]: the backbone with given tables, no head.
pub const fn standalone_plan(config: &ModelConfig, cap: &Capacity) -> Plan {
    Plan::new(config, cap, 0, false)
}

/// Runs the backbone on `pyr` (its given tables) with all-ones input features, in arena bytes
/// taken from `carver` ([`crate::backbone::plan::bytes`]); `observe` sees every block output
/// (`Scope::Encoder`/`Scope::Decoder`, rows × width).
pub fn forward<'w>(
    config: &ModelConfig,
    cap: &Capacity,
    weights: &BackboneWeights<'_>,
    pyr: &PyramidView<'_>,
    carver: &mut Carver<'w>,
    observe: impl FnMut(Scope, &[f32], usize),
) -> Result<BackboneOutput<'w>> {
    config.validate()?;
    check_capacity(config, cap, &pyr.levels)?;
    check_given(config, pyr)?;
    let plan = standalone_plan(config, cap);
    let bytes = carver.take_bytes(plan.bytes)?;
    let mut steps = Steps::new(bytes, plan)?;
    run(config, weights, &pyr.levels, Some(pyr), &mut steps, observe)?;
    steps.at(head_step(config))?;
    let l = config.num_stages();
    let [fine, coarse] = steps.into_parts([Kind::Features(1), Kind::Features((l - 1) as u8)])?;
    outputs(config, &pyr.levels, fine, coarse)
}

/// The fine and coarse features of a finished run, from their buffers' bytes.
pub fn outputs<'w>(
    config: &ModelConfig,
    levels: &[Level<'_>],
    fine: &'w mut [u8],
    coarse: &'w mut [u8],
) -> Result<BackboneOutput<'w>> {
    let l = config.num_stages();
    let fine_len = levels[1].points.len() * decoder_out(config, 1);
    let coarse_len = levels[l - 1].points.len() * config.coarse_channels();
    let fine: &'w [f32] = typed::<f32>(fine)?;
    let coarse: &'w [f32] = typed::<f32>(coarse)?;
    Ok(BackboneOutput {
        feats_f: fine.get(..fine_len).ok_or(Error::Internal)?,
        feats_c: coarse.get(..coarse_len).ok_or(Error::Internal)?,
    })
}

/// Where the tables come from: given, or built into the plan's table buffers (their widths,
/// once built).
struct Tables<'g> {
    given: Option<&'g PyramidView<'g>>,
    neighbors: [usize; MAX_STAGES],
    subsampling: [usize; MAX_STAGES],
    upsampling: [usize; MAX_STAGES],
}

/// A table over `bytes` (a built buffer) or the given one.
fn view<'t>(
    given: Option<Table<'t>>,
    bytes: &'t mut [u8],
    rows: usize,
    width: usize,
    pad: usize,
) -> Result<Table<'t>> {
    if let Some(t) = given {
        return Ok(t);
    }
    let bytes: &'t [u8] = bytes;
    Table::in_bytes(bytes, rows, width, pad).ok_or(Error::Internal)
}

/// Builds one table into the buffer `out` with the pyramid scratch of the plan.
fn build_table(
    steps: &mut Steps<'_>,
    out: Kind,
    queries: Level<'_>,
    supports: Level<'_>,
    radius: f32,
    limit: usize,
) -> Result<usize> {
    let [t, keys, q, p, c] = steps.get([
        out,
        layout::KEYS,
        layout::QUERIES,
        layout::POINTS,
        layout::CANDIDATES,
    ])?;
    let mut scratch = RadiusScratch {
        supports: typed::<u64>(keys)?,
        queries: typed::<u64>(q)?,
        points: typed::<Point>(p)?,
        candidates: typed::<u64>(c)?,
    };
    Ok(radius_table_in(queries, supports, radius, limit, t, &mut scratch)?.width)
}

/// The backbone over `levels` into the plan of `steps`: the encoder and decoder outputs end
/// in the buffers `Features(s)`; the fine and coarse ones live on to the head step. Tables
/// come from `given` or are built per level.
pub fn run(
    config: &ModelConfig,
    weights: &BackboneWeights<'_>,
    levels: &[Level<'_>],
    given: Option<&PyramidView<'_>>,
    steps: &mut Steps<'_>,
    mut observe: impl FnMut(Scope, &[f32], usize),
) -> Result<()> {
    let l = config.num_stages();
    if levels.len() != l || weights.encoder.len() < l {
        return Err(Error::Internal);
    }
    let mut tables = Tables {
        given,
        neighbors: [0; MAX_STAGES],
        subsampling: [0; MAX_STAGES],
        upsampling: [0; MAX_STAGES],
    };
    let input_dim = config.backbone.input_dim as usize;
    let groups = config.backbone.group_norm as usize;

    // Encoder.
    for s in 0..l {
        let nq = levels[s].points.len();
        steps.at(level_step(s))?;
        if given.is_none() {
            let r = config.radius(s);
            let lim = config.neighbor_limit(s);
            tables.neighbors[s] = build_table(
                steps,
                Kind::Neighbors(s as u8),
                levels[s],
                levels[s],
                r,
                lim,
            )?;
            if s >= 1 {
                let (q, sup) = (levels[s], levels[s - 1]);
                let r = config.radius(s - 1);
                let lim = config.neighbor_limit(s - 1);
                tables.subsampling[s - 1] =
                    build_table(steps, Kind::Subsampling((s - 1) as u8), q, sup, r, lim)?;
            }
        }
        let blocks = &weights.encoder[s];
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
            steps.at(layout::STEM_STEP)?;
            let [inp, stem, nb, g, rs, pk, st] = steps.get([
                Kind::Input,
                Kind::Stem,
                Kind::Neighbors(0),
                Kind::Gathered(0, 3),
                layout::ROW_SUMS,
                layout::PACK,
                layout::STATS,
            ])?;
            let input = typed::<f32>(inp)?
                .get_mut(..nq * input_dim)
                .ok_or(Error::Internal)?;
            input.fill(1.0);
            let table = view(
                given.map(|p| p.neighbors[0]),
                nb,
                nq,
                tables.neighbors[0],
                nq,
            )?;
            let lv = &levels[0];
            let args = KpConvArgs {
                queries: lv.points,
                supports: lv.points,
                table: &table,
                kernel_points: &conv.kpconv.kernel_points,
                weights: &conv.kpconv.weights,
                bias: &conv.kpconv.bias,
                sigma: config.sigma(0),
                c_in: input_dim,
                c_out: init,
            };
            let out = typed::<f32>(stem)?
                .get_mut(..nq * init)
                .ok_or(Error::Internal)?;
            let mut kp = KpScratch {
                gathered: typed(g)?,
                row_sums: typed(rs)?,
                pack: typed(pk)?,
            };
            ops::kpconv(&args, input, out, &mut kp)?;
            let stats = typed::<f64>(st)?;
            group_norm(out, init, groups, &conv.norm.weight, &conv.norm.bias, stats)?;
            leaky_relu(out);
            observe(scope(0), out, init);
            let io = (Kind::Stem, Kind::Features(0));
            residual(config, res, levels, &tables, steps, (0, 0), io)?;
            observe_features(
                steps,
                Kind::Features(0),
                nq,
                config.stage_channels(0),
                |f, c| observe(scope(1), f, c),
            )?;
        } else {
            let [
                EncoderBlock::Residual(r0),
                EncoderBlock::Residual(r1),
                EncoderBlock::Residual(r2),
            ] = &blocks[..]
            else {
                return Err(Error::Internal);
            };
            let sb = s as u8;
            let ios = [
                (Kind::Features(sb - 1), Kind::Strided(sb)),
                (Kind::Strided(sb), Kind::Features(sb)),
                (Kind::Features(sb), Kind::Features(sb)),
            ];
            for (b, (w, io)) in [r0, r1, r2].into_iter().zip(ios).enumerate() {
                residual(config, w, levels, &tables, steps, (s, b), io)?;
                let width = layout::block_widths(config, s, b).1;
                observe_features(steps, io.1, nq, width, |f, c| observe(scope(b), f, c))?;
            }
        }
    }

    // Decoder: latent_s = Unary([up(latent_{s+1}) ‖ f_s]) for s = L−2 … 1 (facts §3.3),
    // written over f_s, which nothing reads again.
    for (di, s) in (1..l - 1).rev().enumerate() {
        let u: &Unary<'_> = weights.decoder.get(di).ok_or(Error::Internal)?;
        decoder(config, u, levels, &mut tables, steps, s)?;
        let out = decoder_out(config, s);
        let nq = levels[s].points.len();
        observe_features(steps, Kind::Features(s as u8), nq, out, |f, c| {
            observe(Scope::Decoder { stage: s as u8 }, f, c)
        })?;
    }
    Ok(())
}

/// Shows the first `rows × width` of buffer `kind` to `f`.
fn observe_features(
    steps: &mut Steps<'_>,
    kind: Kind,
    rows: usize,
    width: usize,
    f: impl FnOnce(&[f32], usize),
) -> Result<()> {
    let [b] = steps.get([kind])?;
    let x = typed::<f32>(b)?
        .get(..rows * width)
        .ok_or(Error::Internal)?;
    f(x, width);
    Ok(())
}

/// One ResidualBlock (facts §3.2), block `b` of level `s`, from buffer `io.0` (support rows ×
/// `c_in`) into `io.1` (query rows × `c_out`); in place when both are the same buffer (the
/// identity shortcut). Four steps: the shortcut into the destination, `unary1`, KPConv, and
/// `unary2` added to the destination.
#[allow(clippy::too_many_arguments)]
fn residual(
    config: &ModelConfig,
    w: &ResidualBlock<'_>,
    levels: &[Level<'_>],
    tables: &Tables<'_>,
    steps: &mut Steps<'_>,
    (s, b): (usize, usize),
    (x_kind, dst_kind): (Kind, Kind),
) -> Result<()> {
    let groups = config.backbone.group_norm as usize;
    let (c_in, c_out) = layout::block_widths(config, s, b);
    let mid = c_out / 4;
    let (sup_level, radius_stage) = if w.strided { (s - 1, s - 1) } else { (s, s) };
    let supports = levels[sup_level].points;
    let queries = levels[s].points;
    let (ns, nq) = (supports.len(), queries.len());
    let table_kind = if w.strided {
        Kind::Subsampling((s - 1) as u8)
    } else {
        Kind::Neighbors(s as u8)
    };
    let (given, width) = if w.strided {
        (
            tables.given.map(|p| p.subsampling[s - 1]),
            tables.subsampling[s - 1],
        )
    } else {
        (tables.given.map(|p| p.neighbors[s]), tables.neighbors[s])
    };
    let in_place = x_kind == dst_kind;
    let (sb, bb) = (s as u8, b as u8);

    // Shortcut into the destination: max-pool (strided), identity, or the projection.
    steps.at(block_step(s, b, 0))?;
    if !in_place {
        let [xb, db, tb, pk, st] =
            steps.get([x_kind, dst_kind, table_kind, layout::PACK, layout::STATS])?;
        let x = typed::<f32>(xb)?.get(..ns * c_in).ok_or(Error::Internal)?;
        let dst = typed::<f32>(db)?
            .get_mut(..nq * c_out)
            .ok_or(Error::Internal)?;
        match (&w.shortcut, w.strided) {
            (None, true) => {
                if c_in != c_out {
                    return Err(Error::Internal);
                }
                let table = view(given, tb, nq, width, ns)?;
                max_pool(x, c_in, &table, dst)?;
            }
            (None, false) => {
                if c_in != c_out {
                    return Err(Error::Internal);
                }
                dst.copy_from_slice(&x[..nq * c_in]);
            }
            (Some(u), false) => {
                let pack = typed::<f32>(pk)?;
                linear(
                    &x[..nq * c_in],
                    nq,
                    c_in,
                    &u.mlp.weight,
                    &u.mlp.bias,
                    c_out,
                    dst,
                    pack,
                )?;
                if let Some(n) = &u.norm {
                    group_norm(dst, c_out, groups, &n.weight, &n.bias, typed(st)?)?;
                }
            }
            // The layout family has no strided block that changes width (facts §3.3).
            (Some(_), true) => return Err(Error::Internal),
        }
    } else if w.shortcut.is_some() || w.strided || c_in != c_out {
        return Err(Error::Internal);
    }

    // unary1 on the supports.
    steps.at(block_step(s, b, 1))?;
    {
        let [xb, ub, pk, st] =
            steps.get([x_kind, Kind::Unary1(sb, bb), layout::PACK, layout::STATS])?;
        let x = typed::<f32>(xb)?.get(..ns * c_in).ok_or(Error::Internal)?;
        let u1 = typed::<f32>(ub)?
            .get_mut(..ns * mid)
            .ok_or(Error::Internal)?;
        let pack = typed::<f32>(pk)?;
        let un = &w.unary1;
        linear(x, ns, c_in, &un.mlp.weight, &un.mlp.bias, mid, u1, pack)?;
        if let Some(n) = &un.norm {
            group_norm(u1, mid, groups, &n.weight, &n.bias, typed(st)?)?;
        }
        leaky_relu(u1);
    }

    // KPConv supports → queries, then norm_conv + LeakyReLU.
    steps.at(block_step(s, b, 2))?;
    {
        let [ub, kb, tb, g, rs, pk, st] = steps.get([
            Kind::Unary1(sb, bb),
            Kind::Conv(sb, bb),
            table_kind,
            Kind::Gathered(sb, bb),
            layout::ROW_SUMS,
            layout::PACK,
            layout::STATS,
        ])?;
        let u1 = typed::<f32>(ub)?.get(..ns * mid).ok_or(Error::Internal)?;
        let kp = typed::<f32>(kb)?
            .get_mut(..nq * mid)
            .ok_or(Error::Internal)?;
        let table = view(given, tb, nq, width, ns)?;
        let args = KpConvArgs {
            queries,
            supports,
            table: &table,
            kernel_points: &w.kpconv.kernel_points,
            weights: &w.kpconv.weights,
            bias: &w.kpconv.bias,
            sigma: config.sigma(radius_stage),
            c_in: mid,
            c_out: mid,
        };
        let mut scratch = KpScratch {
            gathered: typed(g)?,
            row_sums: typed(rs)?,
            pack: typed(pk)?,
        };
        ops::kpconv(&args, u1, kp, &mut scratch)?;
        let nc = &w.norm_conv;
        group_norm(kp, mid, groups, &nc.weight, &nc.bias, typed(st)?)?;
        leaky_relu(kp);
    }

    // unary2 (no activation), added to the shortcut in the destination.
    steps.at(block_step(s, b, 3))?;
    let [kb, yb, db, pk, st] = steps.get([
        Kind::Conv(sb, bb),
        Kind::Unary2(sb, bb),
        dst_kind,
        layout::PACK,
        layout::STATS,
    ])?;
    let kp = typed::<f32>(kb)?.get(..nq * mid).ok_or(Error::Internal)?;
    let y = typed::<f32>(yb)?
        .get_mut(..nq * c_out)
        .ok_or(Error::Internal)?;
    let pack = typed::<f32>(pk)?;
    let u2 = &w.unary2;
    linear(kp, nq, mid, &u2.mlp.weight, &u2.mlp.bias, c_out, y, pack)?;
    if let Some(n) = &u2.norm {
        group_norm(y, c_out, groups, &n.weight, &n.bias, typed(st)?)?;
    }
    let dst = typed::<f32>(db)?
        .get_mut(..nq * c_out)
        .ok_or(Error::Internal)?;
    for (d, &v) in dst.iter_mut().zip(y.iter()) {
        *d += v;
    }
    leaky_relu(dst);
    Ok(())
}

/// The decoder at level s (facts §3.3): the up-part of the weight applied at the coarse level
/// (exact: the nearest-neighbour gather commutes with it), then the skip part row tile by row
/// tile over the skip features, which the output replaces.
fn decoder(
    config: &ModelConfig,
    u: &Unary<'_>,
    levels: &[Level<'_>],
    tables: &mut Tables<'_>,
    steps: &mut Steps<'_>,
    s: usize,
) -> Result<()> {
    let nq = levels[s].points.len();
    let nc = levels[s + 1].points.len();
    // The coarser input is f_{L−1} or the previous decoder output; both are c_{s+1} wide.
    let c_up = config.stage_channels(s + 1);
    let c_skip = config.stage_channels(s);
    let out = decoder_out(config, s);
    let k_total = c_up + c_skip;
    let sb = s as u8;

    steps.at(decoder_step(config, s, 0))?;
    if tables.given.is_none() {
        let r = config.radius(s + 1);
        tables.upsampling[s] =
            build_table(steps, Kind::Upsampling(sb), levels[s], levels[s + 1], r, 1)?;
    }
    {
        let [fb, zb, pk] = steps.get([Kind::Features(sb + 1), Kind::Coarse(sb), layout::PACK])?;
        let f = typed::<f32>(fb)?.get(..nc * c_up).ok_or(Error::Internal)?;
        let z = typed::<f32>(zb)?
            .get_mut(..nc * out)
            .ok_or(Error::Internal)?;
        let layout = WeightLayout::NxK {
            col0: 0,
            ld: k_total,
        };
        let pack = typed::<f32>(pk)?;
        ops::matmul_weight(f, nc, c_up, &u.mlp.weight, layout, out, z, out, false, pack)?;
    }

    steps.at(decoder_step(config, s, 1))?;
    let [fb, zb, ub, tb, pk, st] = steps.get([
        Kind::Features(sb),
        Kind::Coarse(sb),
        Kind::Upsampling(sb),
        layout::TILE,
        layout::PACK,
        layout::STATS,
    ])?;
    let f = typed::<f32>(fb)?;
    let z = typed::<f32>(zb)?.get(..nc * out).ok_or(Error::Internal)?;
    let up = view(
        tables.given.map(|p| p.upsampling[s]),
        ub,
        nq,
        tables.upsampling[s],
        nc,
    )?;
    let tile = typed::<f32>(tb)?;
    let pack = typed::<f32>(pk)?;
    if f.len() < nq * c_skip.max(out) {
        return Err(Error::Internal);
    }
    let layout = WeightLayout::NxK {
        col0: c_up,
        ld: k_total,
    };
    // Rows move from stride c_skip to stride out in place: ascending when the stride shrinks,
    // descending when it grows, so no tile overwrites rows not yet read.
    let tiles = nq.div_ceil(layout::TILE_ROWS);
    for t in 0..tiles {
        let t = if out <= c_skip { t } else { tiles - 1 - t };
        let r0 = t * layout::TILE_ROWS;
        let r1 = (r0 + layout::TILE_ROWS).min(nq);
        let rows = r1 - r0;
        let y = tile.get_mut(..rows * out).ok_or(Error::Internal)?;
        let x = &f[r0 * c_skip..r1 * c_skip];
        ops::matmul_weight(
            x,
            rows,
            c_skip,
            &u.mlp.weight,
            layout,
            out,
            y,
            out,
            false,
            pack,
        )?;
        for (i, row) in y.chunks_exact_mut(out).enumerate() {
            let n = up.row(r0 + i).first().unwrap_or(up.pad);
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
        f[r0 * out..r1 * out].copy_from_slice(y);
    }
    let y = &mut f[..nq * out];
    if let Some(norm) = &u.norm {
        let groups = config.backbone.group_norm as usize;
        group_norm(y, out, groups, &norm.weight, &norm.bias, typed(st)?)?;
        leaky_relu(y);
    }
    Ok(())
}
