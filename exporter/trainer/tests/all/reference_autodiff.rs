//! The burn reference backbone on a small random problem: gradients reach every parameter
//! through every op, agree with finite differences, and loading is strict.

use std::collections::BTreeMap;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Gradients, Tensor};
use speal_core::model::schema::{Scope, for_each_tensor};
use speal_core::pyramid::{Level, PyramidView, Table};
use speal_core::{ModelConfig, Preset};
use speal_exporter::blob::SplitMix64;
use speal_exporter::import::{StateDict, TensorData};
use speal_trainer::reference::{
    Backbone, PyramidTensors, ReferenceError, autodiff_device, plain_device,
};

// ---------------------------------------------------------------------------------------------
// A small pyramid built by brute force (facts §1.4–1.6, without the C++ ordering quirks).
// ---------------------------------------------------------------------------------------------

type Owned = (Vec<u32>, usize, u32);

/// Levels and tables of a two-cloud pyramid, owned.
struct Pyramid {
    points: Vec<Vec<[f32; 3]>>,
    n_ref: Vec<usize>,
    neighbors: Vec<Owned>,
    subsampling: Vec<Owned>,
    upsampling: Vec<Owned>,
}

/// Voxel means of `cloud` (voxel `v`), in voxel-key order.
fn grid_subsample(cloud: &[[f32; 3]], v: f32) -> Vec<[f32; 3]> {
    let mut cells: BTreeMap<[i64; 3], ([f64; 3], usize)> = BTreeMap::new();
    for p in cloud {
        let key = p.map(|x| (x / v).floor() as i64);
        let cell = cells.entry(key).or_insert(([0.0; 3], 0));
        for (sum, &x) in cell.0.iter_mut().zip(p) {
            *sum += f64::from(x);
        }
        cell.1 += 1;
    }
    cells
        .values()
        .map(|(s, n)| s.map(|x| (x / *n as f64) as f32))
        .collect()
}

/// Radius table of stacked queries against stacked supports, per cloud (`q_ref`, `s_ref` rows
/// of each belong to the reference): nearest first, at most `limit`, padded with the support
/// count to the widest row.
fn radius_table(
    queries: &[[f32; 3]],
    q_ref: usize,
    supports: &[[f32; 3]],
    s_ref: usize,
    r: f32,
    limit: usize,
) -> Owned {
    let rows: Vec<Vec<u32>> = queries
        .iter()
        .enumerate()
        .map(|(i, q)| {
            let range = if i < q_ref {
                0..s_ref
            } else {
                s_ref..supports.len()
            };
            let mut found: Vec<(f32, u32)> = range
                .filter_map(|j| {
                    let d2: f32 = (0..3).map(|a| (supports[j][a] - q[a]).powi(2)).sum();
                    (d2 < r * r).then_some((d2, j as u32))
                })
                .collect();
            found.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            found.truncate(limit);
            found.into_iter().map(|(_, j)| j).collect()
        })
        .collect();
    let width = rows.iter().map(Vec::len).max().unwrap_or(0).max(1);
    let pad = supports.len() as u32;
    let mut flat = Vec::with_capacity(rows.len() * width);
    for row in rows {
        let n = row.len();
        flat.extend(row);
        flat.extend(std::iter::repeat_n(pad, width - n));
    }
    (flat, width, pad)
}

impl Pyramid {
    /// `n_ref` + `n_src` random points in a cube of side `side`, subsampled with the config.
    fn random(config: &ModelConfig, n_ref: usize, n_src: usize, side: f32, seed: u64) -> Self {
        let mut rng = SplitMix64(seed);
        let mut cloud = |n: usize| -> Vec<[f32; 3]> {
            (0..n)
                .map(|_| [(); 3].map(|_| (rng.next_f32() + 1.0) * 0.5 * side))
                .collect()
        };
        let (mut r, mut s) = (cloud(n_ref), cloud(n_src));
        let l = config.num_stages();
        let mut p = Pyramid {
            points: Vec::new(),
            n_ref: Vec::new(),
            neighbors: Vec::new(),
            subsampling: Vec::new(),
            upsampling: Vec::new(),
        };
        for level in 0..l {
            if level > 0 {
                r = grid_subsample(&r, config.voxel_size(level));
                s = grid_subsample(&s, config.voxel_size(level));
            }
            p.n_ref.push(r.len());
            p.points.push(r.iter().chain(&s).copied().collect());
        }
        for level in 0..l {
            let (pts, nr) = (&p.points[level], p.n_ref[level]);
            let (rad, lim) = (config.radius(level), config.neighbor_limit(level));
            p.neighbors.push(radius_table(pts, nr, pts, nr, rad, lim));
            if level + 1 < l {
                let (coarse, cr) = (&p.points[level + 1], p.n_ref[level + 1]);
                p.subsampling
                    .push(radius_table(coarse, cr, pts, nr, rad, lim));
                let (rad, lim) = (config.radius(level + 1), config.neighbor_limit(level + 1));
                p.upsampling
                    .push(radius_table(pts, nr, coarse, cr, rad, lim));
            }
        }
        p
    }

    fn view(&self) -> PyramidView<'_> {
        fn t(x: &Owned) -> Table<'_> {
            Table {
                indices: speal_core::pyramid::Indices::U32(&x.0),
                width: x.1,
                pad: x.2,
            }
        }
        let mut v = PyramidView::default();
        for (points, &n_ref) in self.points.iter().zip(&self.n_ref) {
            v.levels.push(Level { points, n_ref }).unwrap();
        }
        for x in &self.neighbors {
            v.neighbors.push(t(x)).unwrap();
        }
        for x in &self.subsampling {
            v.subsampling.push(t(x)).unwrap();
        }
        for x in &self.upsampling {
            v.upsampling.push(t(x)).unwrap();
        }
        v
    }
}

// ---------------------------------------------------------------------------------------------
// Random weights under the official keys.
// ---------------------------------------------------------------------------------------------

/// Every backbone tensor of `config` (keys and shapes from the schema), random but well scaled:
/// kernel points inside the layer's radius, fan-in scaled weights, GroupNorm γ near 1.
fn random_weights(config: &ModelConfig, seed: u64) -> StateDict {
    let mut rng = SplitMix64(seed);
    let mut state = StateDict::default();
    for_each_tensor(config, |key, shape| {
        let stage = match key.scope {
            // A strided block convolves on the finer level (facts §2 table).
            Scope::Encoder { stage, block } if block == 0 && stage > 0 => stage as usize - 1,
            Scope::Encoder { stage, .. } | Scope::Decoder { stage } => stage as usize,
            _ => return,
        };
        let dims: Vec<usize> = shape.dims().iter().map(|&d| d as usize).collect();
        let n: usize = dims.iter().product();
        let local = key.local;
        let (offset, scale) = if local.ends_with("kernel_points") {
            (0.0, 0.66 * config.radius(stage))
        } else if local.ends_with("norm.weight") {
            (1.0, 0.2)
        } else if local.ends_with("mlp.weight") || local.ends_with("KPConv.weights") {
            (0.0, (3.0 / dims[1] as f32).sqrt())
        } else {
            (0.0, 0.2)
        };
        let values = (0..n).map(|_| offset + scale * rng.next_f32()).collect();
        let data = TensorData {
            shape: dims,
            values,
        };
        state.tensors.insert(key.to_string(), data);
    })
    .unwrap();
    state
}

// ---------------------------------------------------------------------------------------------
// The problem: 3DMatch small layout, a few hundred points per cloud, a fixed linear loss.
// ---------------------------------------------------------------------------------------------

struct Problem {
    config: ModelConfig,
    pyramid: Pyramid,
    state: StateDict,
}

impl Problem {
    fn new() -> Self {
        let config = Preset::GeoTransformer3DMatchSmall.config();
        let pyramid = Pyramid::random(&config, 450, 380, 0.4, 7);
        let state = random_weights(&config, 11);
        Problem {
            config,
            pyramid,
            state,
        }
    }

    /// Fixed random loss weights for the fine and coarse features.
    fn loss_weights(&self, rows_f: usize, rows_c: usize) -> (Vec<f32>, Vec<f32>) {
        let mut rng = SplitMix64(99);
        let f = (0..rows_f * self.config.backbone.output_dim as usize)
            .map(|_| rng.next_f32())
            .collect();
        let c = (0..rows_c * self.config.coarse_channels())
            .map(|_| rng.next_f32())
            .collect();
        (f, c)
    }

    fn feats(&self, device: &burn::tensor::Device) -> Tensor<2> {
        Tensor::ones([self.pyramid.points[0].len(), 1], device)
    }

    /// Loss on the plain device, summed on the host in f64.
    fn plain_loss(&self, state: &StateDict) -> f64 {
        let device = plain_device();
        let model = Backbone::load(&self.config, state, &device).unwrap();
        let pyramid = PyramidTensors::from_view(&self.pyramid.view(), &device).unwrap();
        let out = model.forward(self.feats(&device), &pyramid);
        let fine = out.fine.try_into_vec_as::<f32>().unwrap();
        let coarse = out.coarse.try_into_vec_as::<f32>().unwrap();
        let (wf, wc) = self.loss_weights(
            fine.len() / self.config.backbone.output_dim as usize,
            coarse.len() / self.config.coarse_channels(),
        );
        let dot = |a: &[f32], b: &[f32]| -> f64 {
            a.iter()
                .zip(b)
                .map(|(&x, &y)| f64::from(x) * f64::from(y))
                .sum()
        };
        dot(&fine, &wf) + dot(&coarse, &wc)
    }
}

/// Collects every float parameter's gradient statistics by module path.
struct GradStats<'g> {
    grads: &'g Gradients,
    path: Vec<String>,
    /// (path, elements, finite, non-zero elements).
    seen: Vec<(String, usize, bool, usize)>,
}

impl ModuleVisitor for GradStats<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_owned());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let name = self.path.join(".");
        let numel = param.shape().num_elements();
        let Some(grad) = param.val().grad(self.grads) else {
            self.seen.push((name, numel, false, 0));
            return;
        };
        let g = grad.try_into_vec_as::<f32>().unwrap();
        let finite = g.iter().all(|x| x.is_finite());
        let nonzero = g.iter().filter(|&&x| x != 0.0).count();
        self.seen.push((name, numel, finite, nonzero));
    }
}

#[test]
fn gradients_reach_every_parameter_and_match_finite_differences() {
    let problem = Problem::new();
    let device = autodiff_device();
    let model = Backbone::load(&problem.config, &problem.state, &device).unwrap();
    let pyramid = PyramidTensors::from_view(&problem.pyramid.view(), &device).unwrap();
    let out = model.forward(problem.feats(&device), &pyramid);
    let [rows_f, cf] = out.fine.dims();
    let [rows_c, cc] = out.coarse.dims();
    assert_eq!(rows_f, problem.pyramid.points[1].len());
    assert_eq!(cf, problem.config.backbone.output_dim as usize);
    assert_eq!(rows_c, problem.pyramid.points[3].len());
    assert_eq!(cc, problem.config.coarse_channels());
    let (wf, wc) = problem.loss_weights(rows_f, rows_c);
    let wf = Tensor::<2>::from_data(burn::tensor::TensorData::new(wf, [rows_f, cf]), &device);
    let wc = Tensor::<2>::from_data(burn::tensor::TensorData::new(wc, [rows_c, cc]), &device);
    let loss = (out.fine * wf).sum() + (out.coarse * wc).sum();
    let grads = loss.backward();

    // Every trainable tensor: a finite gradient, non-zero somewhere.
    let mut stats = GradStats {
        grads: &grads,
        path: Vec::new(),
        seen: Vec::new(),
    };
    model.visit(&mut stats);
    let trainable = problem
        .state
        .tensors
        .keys()
        .filter(|k| !k.ends_with("kernel_points"))
        .count();
    assert_eq!(
        stats.seen.len(),
        trainable,
        "one Param per non-buffer tensor"
    );
    for (name, numel, finite, nonzero) in &stats.seen {
        assert!(*finite, "{name}: missing or non-finite gradient");
        assert!(
            *nonzero > 0,
            "{name}: gradient is zero everywhere ({numel} elements)"
        );
    }
    println!(
        "{} parameter tensors, all with finite non-zero gradients",
        stats.seen.len()
    );

    // Finite differences on the largest-gradient element of a few tensors, one per op kind.
    fn grad<const D: usize>(p: &Param<Tensor<D>>, grads: &Gradients) -> Vec<f32> {
        let g = p.val().grad(grads).expect("a gradient");
        g.try_into_vec_as::<f32>().unwrap()
    }
    let picks = [
        (
            "backbone.decoder2.mlp.weight",
            grad(&model.decoder[1].mlp.weight, &grads),
        ),
        (
            "backbone.encoder1_1.KPConv.weights",
            grad(&model.encoder1_1.kpconv.weights, &grads),
        ),
        (
            "backbone.encoder1_1.norm.norm.weight",
            grad(&model.encoder1_1.norm.weight, &grads),
        ),
        (
            "backbone.encoder2_1.unary1.mlp.weight",
            grad(&model.encoder[1][0].unary1.mlp.weight, &grads),
        ),
        (
            "backbone.encoder3_2.KPConv.weights",
            grad(&model.encoder[2][1].kpconv.weights, &grads),
        ),
        (
            "backbone.encoder4_3.norm_conv.norm.bias",
            grad(&model.encoder[3][2].norm_conv.bias, &grads),
        ),
    ];
    for (key, g) in picks {
        let (i, &analytic) = g
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
            .unwrap();
        let eps = 1e-3f32;
        let shifted = |delta: f32| {
            let mut state = problem.state.clone();
            state.tensors.get_mut(key).unwrap().values[i] += delta;
            problem.plain_loss(&state)
        };
        let numeric = (shifted(eps) - shifted(-eps)) / (2.0 * f64::from(eps));
        let err = (numeric - f64::from(analytic)).abs();
        println!("{key}[{i}]: autodiff {analytic:.6e}, finite difference {numeric:.6e}");
        assert!(
            err <= 2e-2 * f64::from(analytic.abs()) + 1e-3,
            "{key}[{i}]: autodiff {analytic} vs finite difference {numeric}"
        );
    }
}

#[test]
fn plain_and_autodiff_forward_agree() {
    let problem = Problem::new();
    let run = |device: burn::tensor::Device| {
        let model = Backbone::load(&problem.config, &problem.state, &device).unwrap();
        let pyramid = PyramidTensors::from_view(&problem.pyramid.view(), &device).unwrap();
        let out = model.forward(problem.feats(&device), &pyramid);
        let loss = out.fine.clone().sum() + out.coarse.clone().sum();
        let values = out.fine.detach().try_into_vec_as::<f32>().unwrap();
        if device.is_autodiff() {
            // Release the recorded graph.
            let _ = loss.backward();
        }
        values
    };
    let plain = run(plain_device());
    let autodiff = run(autodiff_device());
    assert_eq!(plain, autodiff);

    // A model loaded for training moves to the plain backend with `valid()`.
    let trained = Backbone::load(&problem.config, &problem.state, &autodiff_device()).unwrap();
    let model = trained.valid();
    let device = plain_device();
    let pyramid = PyramidTensors::from_view(&problem.pyramid.view(), &device).unwrap();
    let out = model.forward(problem.feats(&device), &pyramid);
    assert!(!out.fine.is_autodiff());
    assert_eq!(out.fine.try_into_vec_as::<f32>().unwrap(), plain);
    let names: Vec<String> = {
        let device = plain_device();
        let model = Backbone::load(&problem.config, &problem.state, &device).unwrap();
        let pyramid = PyramidTensors::from_view(&problem.pyramid.view(), &device).unwrap();
        let out = model.forward(problem.feats(&device), &pyramid);
        out.blocks.into_iter().map(|(n, _)| n).collect()
    };
    assert_eq!(names.first().map(String::as_str), Some("encoder1_1"));
    assert_eq!(names.last().map(String::as_str), Some("decoder2"));
    assert_eq!(
        names.len(),
        2 + 3 * 3 + 2,
        "encoder blocks + decoder3, decoder2"
    );
}

#[test]
fn every_layout_runs() {
    for stages in [3usize, 5] {
        let mut config = Preset::GeoTransformer3DMatchSmall.config();
        config.backbone.num_stages = stages as u8;
        config.backbone.init_dim = 8;
        config.backbone.group_norm = 2;
        config.backbone.output_dim = 12;
        config.backbone.neighbor_limits = [0; 8];
        config.backbone.neighbor_limits[..stages].fill(30);
        config.transformer.input_dim = config.coarse_channels() as u16;
        config.validate().unwrap();
        let pyramid = Pyramid::random(&config, 300, 260, 0.6, 3);
        let state = random_weights(&config, 5);
        let device = plain_device();
        let model = Backbone::load(&config, &state, &device).unwrap();
        let tensors = PyramidTensors::from_view(&pyramid.view(), &device).unwrap();
        let out = model.forward(
            Tensor::ones([pyramid.points[0].len(), 1], &device),
            &tensors,
        );
        assert_eq!(out.fine.dims(), [pyramid.points[1].len(), 12]);
        assert_eq!(
            out.coarse.dims(),
            [pyramid.points[stages - 1].len(), 8 << stages]
        );
        assert_eq!(out.blocks.len(), 2 + 3 * (stages - 1) + (stages - 2));
        let fine = out.fine.try_into_vec_as::<f32>().unwrap();
        assert!(fine.iter().all(|x| x.is_finite()));
    }
}

#[test]
fn loading_is_strict() {
    let problem = Problem::new();
    let device = plain_device();
    let key = "backbone.encoder2_2.unary_shortcut.norm.norm.bias";

    let mut missing = problem.state.clone();
    missing.tensors.remove(key).unwrap();
    match Backbone::load(&problem.config, &missing, &device) {
        Err(ReferenceError::Missing(k)) => assert_eq!(k, key),
        other => panic!("expected a missing-key error, got {other:?}"),
    }

    let mut misshaped = problem.state.clone();
    let t = misshaped
        .tensors
        .get_mut("backbone.encoder3_1.KPConv.weights")
        .unwrap();
    t.shape = vec![t.shape[0], t.shape[2], t.shape[1] * 2];
    t.values.extend_from_within(..);
    let err = Backbone::load(&problem.config, &misshaped, &device).unwrap_err();
    assert!(
        matches!(&err, ReferenceError::Shape { key, .. } if key == "backbone.encoder3_1.KPConv.weights"),
        "{err}"
    );

    // A pyramid with the wrong padding value is refused.
    let mut pyramid = Problem::new().pyramid;
    pyramid.neighbors[1].2 += 1;
    assert!(matches!(
        PyramidTensors::from_view(&pyramid.view(), &device),
        Err(ReferenceError::Pyramid(_))
    ));
}
