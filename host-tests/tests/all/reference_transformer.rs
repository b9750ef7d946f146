//! The burn reference transformer against the official GeoTransformer outputs of the shared golden
//! cases (facts §4; `transformer.npz`), and the SEM / skeleton-aware transformer on random weights
//! (spec §2–§3): invariants, degenerate inputs and gradient flow on the autodiff device.

use speal_core::ModelConfig;
use speal_core::Preset;
use speal_core::config::Reduction;
use speal_core::model::schema::for_each_tensor;
use speal_exporter::blob::SplitMix64;
use speal_exporter::import::read_safetensors;
use speal_host_tests::golden::{Array, Golden};
use speal_host_tests::{golden_config, random_state};
use speal_testkit::Tol;
use speal_trainer::reference::burn::module::{Module, ModuleVisitor, Param};
use speal_trainer::reference::burn::tensor::{Device, Tensor, TensorData as Data};
use speal_trainer::reference::{
    CoarseHead, CoarseOutput, ReferenceError, autodiff_device, plain_device,
};

/// Element-wise tolerance: |a − b| ≤ TOL · max(1, |b|).
const TOL: f32 = 1e-4;

fn values<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    t.clone().try_into_vec_as::<f32>().unwrap()
}

/// Worst scaled error of `got` against the golden `want`; ∞ past `TOL`.
fn compare(name: &str, got: &[f32], want: &Array) -> f32 {
    assert_eq!(got.len(), want.f32().len(), "{name}: element count");
    match speal_testkit::check(name, got, want.f32(), Tol::scaled(TOL.into())) {
        Ok(w) => {
            println!(
                "  {name:<26} {:>12?} worst scaled error {w:.3e}",
                want.shape
            );
            w as f32
        }
        Err(m) => {
            println!("  {m}");
            f32::INFINITY
        }
    }
}

fn to_points(v: &[f32]) -> Vec<[f32; 3]> {
    v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

fn tensor2(v: Vec<f32>, shape: [usize; 2], device: &Device) -> Tensor<2> {
    Tensor::from_data(Data::new(v, shape), device)
}

fn check_golden(case: &str) {
    let config = golden_config(case);
    let golden = Golden::case(case);
    let state = read_safetensors(&golden.dir.join("model.safetensors")).unwrap();
    let device = plain_device();
    let model = CoarseHead::load(&config, &state, &device).unwrap();
    assert!(model.sem.is_none());

    let last = config.num_stages() - 1;
    let inputs = golden.npz("inputs");
    let points = to_points(inputs.get(&format!("points_{last}")).f32());
    let n_ref = inputs.get(&format!("lengths_{last}")).i64()[0] as usize;
    let feats_c = golden.npz("backbone");
    let feats_c = feats_c.get("feats_c");
    let c = feats_c.shape[1];
    let (fr, fs) = feats_c.f32().split_at(n_ref * c);
    let n_src = points.len() - n_ref;
    let out = model
        .forward(
            &points[..n_ref],
            tensor2(fr.to_vec(), [n_ref, c], &device),
            &points[n_ref..],
            tensor2(fs.to_vec(), [n_src, c], &device),
        )
        .unwrap();

    println!("{case}:");
    let want = golden.npz("transformer");
    let mut worst = 0f32;
    for (side, cloud, pts) in [
        ("ref", &out.ref_, &points[..n_ref]),
        ("src", &out.src, &points[n_ref..]),
    ] {
        assert_eq!(cloud.tokens, pts);
        let mut check = |name: String, got: Vec<f32>| {
            worst = worst.max(compare(&name, &got, want.get(&name)));
        };
        check(format!("in_proj_{side}"), values(&cloud.in_proj));
        let rows = want.get(&format!("embedding_{side}_first_rows")).shape[0];
        let emb = model.transformer.structure_embedding(&cloud.tokens);
        let [_, m, d] = emb.dims();
        check(
            format!("embedding_{side}_first_rows"),
            values(&emb.slice([0..rows, 0..m, 0..d])),
        );
        for (i, (layer, got)) in model
            .transformer
            .layers
            .iter()
            .zip(&cloud.layers)
            .enumerate()
        {
            let kind = if layer.cross { "cross" } else { "self" };
            check(format!("layer{i}_{kind}_{side}"), values(got));
        }
        check(format!("{side}_feats_c_raw"), values(&cloud.feats_raw));
        check(format!("{side}_feats_c"), values(&cloud.feats));
    }
    println!("{case}: max scaled error {worst:.3e}");
    assert!(
        worst <= TOL,
        "{case}: scaled error {worst:.3e} above {TOL:.0e}"
    );
}

#[test]
fn kitti_small_transformer_matches_golden() {
    check_golden("geotransformer_kitti_small");
}

#[test]
fn threedmatch_small_transformer_matches_golden() {
    check_golden("geotransformer_3dmatch_small");
}

/// `n` points in a 20 m box and `[n, c]` non-negative features.
fn random_cloud(n: usize, c: usize, seed: u64) -> (Vec<[f32; 3]>, Vec<f32>) {
    let mut rng = SplitMix64(seed);
    let points = (0..n)
        .map(|_| {
            [
                10.0 * rng.next_f32(),
                10.0 * rng.next_f32(),
                3.0 * rng.next_f32(),
            ]
        })
        .collect();
    let feats = (0..n * c).map(|_| 0.5 + 0.5 * rng.next_f32()).collect();
    (points, feats)
}

fn skeleton_config() -> ModelConfig {
    let c = Preset::SpealKittiSmall.config();
    c.validate().unwrap();
    c
}

fn run(
    model: &CoarseHead,
    config: &ModelConfig,
    (n_ref, n_src): (usize, usize),
    device: &Device,
) -> Result<CoarseOutput, ReferenceError> {
    let c = config.coarse_channels();
    let (pr, fr) = random_cloud(n_ref, c, 11);
    let (ps, fs) = random_cloud(n_src, c, 12);
    model.forward(
        &pr,
        tensor2(fr, [n_ref, c], device),
        &ps,
        tensor2(fs, [n_src, c], device),
    )
}

fn assert_unit_rows(name: &str, feats: &Tensor<2>) {
    let [_, c] = feats.dims();
    let v = values(feats);
    assert!(v.iter().all(|x| x.is_finite()), "{name}: non-finite");
    for (i, row) in v.chunks_exact(c).enumerate() {
        let norm = row.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5, "{name} row {i}: norm {norm}");
    }
}

#[test]
fn skeleton_model_runs_with_sem_invariants() {
    let config = skeleton_config();
    let ns = config.skeleton.num_skeleton as usize;
    let state = random_state(&config, 7, 1.0);
    let device = plain_device();
    let model = CoarseHead::load(&config, &state, &device).unwrap();
    let sizes = (40, 36);
    let out = run(&model, &config, sizes, &device).unwrap();
    let c = config.coarse_channels();
    for ((name, cloud), (n, seed)) in [("ref", &out.ref_), ("src", &out.src)]
        .into_iter()
        .zip([(sizes.0, 11), (sizes.1, 12)])
    {
        let (points, _) = random_cloud(n, c, seed);
        let sem = cloud.skeleton.as_ref().expect("skeleton outputs");
        assert_eq!(cloud.num_superpoints(), n);
        assert_eq!(cloud.tokens.len(), n + ns);
        assert_eq!(&cloud.tokens[..n], &points[..]);
        assert_eq!(sem.weights.dims(), [n, ns]);
        assert_eq!(sem.feats.dims(), [ns, c]);
        for (j, s) in values(&sem.weights.clone().sum_dim(0)).iter().enumerate() {
            assert!(
                (s - 1.0).abs() <= 1e-5,
                "{name}: column {j} of W sums to {s}"
            );
        }
        let s = values(&sem.points);
        let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for p in &points {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        for (j, p) in s.chunks_exact(3).enumerate() {
            assert_eq!(cloud.tokens[n + j], [p[0], p[1], p[2]]);
            for a in 0..3 {
                assert!(
                    p[a] >= lo[a] - 1e-4 && p[a] <= hi[a] + 1e-4,
                    "{name}: skeleton point {j} outside the bounding box"
                );
            }
        }
        let r = values(&sem.radii);
        assert_eq!(r.len(), ns);
        assert!(
            r.iter().all(|&r| r.is_finite() && r >= 0.0),
            "{name}: radii {r:?}"
        );
        let l = n + ns;
        let d = config.transformer.hidden_dim as usize;
        assert_eq!(cloud.in_proj.dims(), [l, d]);
        assert_eq!(
            cloud.layers.len(),
            config.transformer.blocks.as_slice().len()
        );
        for x in &cloud.layers {
            assert_eq!(x.dims(), [l, d]);
            assert!(values(x).iter().all(|v| v.is_finite()), "{name}: layer");
        }
        assert!(values(&cloud.feats_raw).iter().all(|v| v.is_finite()));
        assert_eq!(
            cloud.feats.dims(),
            [l, config.transformer.output_dim as usize]
        );
        assert_unit_rows(name, &cloud.feats);
        let rs = model
            .transformer
            .skeleton_structure_embedding(&cloud.tokens, n)
            .unwrap()
            .unwrap();
        assert_eq!(rs.dims(), [l, l, d]);
    }
}

#[test]
fn degenerate_inputs_are_errors() {
    let config = skeleton_config();
    let state = random_state(&config, 7, 1.0);
    let device = plain_device();
    let model = CoarseHead::load(&config, &state, &device).unwrap();
    let k = config.transformer.angle_k as usize;
    let ns = config.skeleton.num_skeleton as usize;
    for sizes in [(k, 30), (30, k), (ns - 1, 30), (30, 1), (0, 30)] {
        let err = run(&model, &config, sizes, &device).unwrap_err();
        assert!(matches!(err, ReferenceError::Input(_)), "{sizes:?}: {err}");
        println!("{sizes:?}: {err}");
    }
    // Exactly N_s superpoints is enough.
    run(&model, &config, (ns, ns), &device).unwrap();
    // Features that do not fit the points or the model.
    let c = config.coarse_channels();
    let (p, f) = random_cloud(20, c, 3);
    let bad = model.forward(
        &p,
        tensor2(f[..19 * c].to_vec(), [19, c], &device),
        &p,
        tensor2(f.clone(), [20, c], &device),
    );
    assert!(matches!(bad, Err(ReferenceError::Input(_))));
    let bad = model.forward(
        &p,
        tensor2(f[..20 * (c - 1)].to_vec(), [20, c - 1], &device),
        &p,
        tensor2(f, [20, c], &device),
    );
    assert!(matches!(bad, Err(ReferenceError::Input(_))));

    // Without the skeleton branch only angle_k + 1 superpoints are needed.
    let plain = Preset::GeoTransformerKittiSmall.config();
    let model = CoarseHead::load(&plain, &random_state(&plain, 5, 1.0), &device).unwrap();
    run(&model, &plain, (k + 1, k + 1), &device).unwrap();
    assert!(matches!(
        run(&model, &plain, (k, 10), &device),
        Err(ReferenceError::Input(_))
    ));
}

#[test]
fn mean_reduction_and_no_skeleton_run() {
    let device = plain_device();
    for (preset, reduction) in [
        (Preset::GeoTransformerKittiSmall, Reduction::Mean),
        (Preset::SpealKittiSmall, Reduction::Mean),
    ] {
        let mut config = preset.config();
        config.transformer.reduction_a = reduction;
        let model = CoarseHead::load(&config, &random_state(&config, 9, 1.0), &device).unwrap();
        let out = run(&model, &config, (25, 30), &device).unwrap();
        assert_unit_rows("ref", &out.ref_.feats);
        assert_unit_rows("src", &out.src.feats);
        assert_eq!(out.ref_.skeleton.is_some(), config.has_skeleton());
    }
}

/// Collects every float parameter's gradient status by module path.
struct GradCheck<'a> {
    grads: &'a speal_trainer::reference::burn::tensor::Gradients,
    path: Vec<String>,
    seen: Vec<(String, Result<(), String>)>,
}

impl ModuleVisitor for GradCheck<'_> {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.path.push(name.to_owned());
    }

    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let status = match param.val().grad(self.grads) {
            None => Err("no gradient".to_owned()),
            Some(g) => {
                let v = values(&g);
                if v.iter().all(|x| x.is_finite()) {
                    if v.iter().any(|&x| x != 0.0) {
                        Ok(())
                    } else {
                        Err("all-zero gradient".to_owned())
                    }
                } else {
                    Err("non-finite gradient".to_owned())
                }
            }
        };
        self.seen.push((self.path.join("."), status));
    }
}

#[test]
fn gradients_reach_every_sem_and_transformer_parameter() {
    let config = skeleton_config();
    let state = random_state(&config, 21, 1.0);
    let device = autodiff_device();
    let model = CoarseHead::load(&config, &state, &device).unwrap();
    let out = run(&model, &config, (30, 28), &device).unwrap();
    let mut rng = SplitMix64(99);
    let mut loss: Option<Tensor<1>> = None;
    let mut add = |t: Tensor<1>| {
        loss = Some(match loss.take() {
            Some(l) => l + t,
            None => t,
        });
    };
    for cloud in [&out.ref_, &out.src] {
        let [l, c] = cloud.feats.dims();
        let probe: Vec<f32> = (0..l * c).map(|_| rng.next_f32()).collect();
        add((cloud.feats.clone() * tensor2(probe, [l, c], &device)).sum());
        let sem = cloud.skeleton.as_ref().unwrap();
        add(sem.radii.clone().sum() + sem.points.clone().sum());
    }
    let grads = loss.unwrap().backward();
    let mut check = GradCheck {
        grads: &grads,
        path: Vec::new(),
        seen: Vec::new(),
    };
    model.visit(&mut check);
    let (expected, _) = speal_core::model::schema::counts(&config).unwrap();
    println!("{} parameters visited", check.seen.len());
    let bad: Vec<_> = check.seen.iter().filter(|(_, s)| s.is_err()).collect();
    assert!(
        bad.is_empty(),
        "parameters without a usable gradient: {bad:?}"
    );
    // Every SEM and transformer tensor of the schema except the `div_term` buffer.
    let mut head = 0;
    for_each_tensor(&config, |key, _| {
        let name = key.to_string();
        if (name.starts_with("sem.") || name.starts_with("transformer."))
            && !name.ends_with("div_term")
        {
            head += 1;
        }
    })
    .unwrap();
    assert!(head < expected);
    assert_eq!(check.seen.len(), head, "visited parameters vs schema");
}

/// Naive f64 helpers over the host state dict, independent of the burn model.
mod naive {
    use speal_exporter::import::StateDict;

    pub struct Lin {
        w: Vec<f64>,
        b: Vec<f64>,
        inp: usize,
    }

    pub fn lin(state: &StateDict, prefix: &str) -> Lin {
        let w = state.get(&format!("{prefix}.weight")).unwrap();
        let b = state.get(&format!("{prefix}.bias")).unwrap();
        Lin {
            w: w.values.iter().map(|&v| v as f64).collect(),
            b: b.values.iter().map(|&v| v as f64).collect(),
            inp: w.shape[1],
        }
    }

    impl Lin {
        pub fn apply(&self, x: &[f64]) -> Vec<f64> {
            self.b
                .iter()
                .enumerate()
                .map(|(o, b)| {
                    b + self.w[o * self.inp..(o + 1) * self.inp]
                        .iter()
                        .zip(x)
                        .map(|(w, x)| w * x)
                        .sum::<f64>()
                })
                .collect()
        }
    }

    pub fn layer_norm(state: &StateDict, prefix: &str, x: &[f64]) -> Vec<f64> {
        let g = &state.get(&format!("{prefix}.weight")).unwrap().values;
        let b = &state.get(&format!("{prefix}.bias")).unwrap().values;
        let n = x.len() as f64;
        let mean = x.iter().sum::<f64>() / n;
        let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        x.iter()
            .enumerate()
            .map(|(i, v)| (v - mean) / (var + 1e-5).sqrt() * g[i] as f64 + b[i] as f64)
            .collect()
    }

    pub fn pe(x: f64, div: &[f64]) -> Vec<f64> {
        div.iter()
            .flat_map(|w| [(x * w).sin(), (x * w).cos()])
            .collect()
    }

    fn norm(v: [f64; 3]) -> f64 {
        (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
    }

    fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
        [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
    }

    fn angle(r: [f64; 3], a: [f64; 3]) -> f64 {
        let c = [
            r[1] * a[2] - r[2] * a[1],
            r[2] * a[0] - r[0] * a[2],
            r[0] * a[1] - r[1] * a[0],
        ];
        let dot = r[0] * a[0] + r[1] * a[1] + r[2] * a[2];
        norm(c).atan2(dot + 0.0)
    }

    /// r^s `[L·L·d]` of spec §3.2.
    #[allow(clippy::too_many_arguments)]
    pub fn skeleton_embedding(
        state: &StateDict,
        tokens: &[[f32; 3]],
        n: usize,
        k_s: usize,
        sigma_d: f64,
        sigma_a: f64,
        div: &[f64],
    ) -> Vec<f64> {
        let y: Vec<[f64; 3]> = tokens
            .iter()
            .map(|p| [p[0] as f64, p[1] as f64, p[2] as f64])
            .collect();
        let s = &y[n..];
        let mut rho = Vec::new();
        let mut knn = Vec::new();
        for (j, yj) in y.iter().enumerate() {
            let mut cand: Vec<(f64, usize)> = (0..s.len())
                .filter(|&x| j < n || x != j - n)
                .map(|x| (norm(sub(s[x], *yj)), x))
                .collect();
            cand.sort_by(|a, b| a.partial_cmp(b).unwrap());
            cand.truncate(k_s);
            rho.push(cand.iter().map(|c| c.0).sum::<f64>());
            knn.push(cand.iter().map(|c| c.1).collect::<Vec<_>>());
        }
        let proj_d = lin(state, "transformer.skeleton_embedding.proj_d");
        let proj_a = lin(state, "transformer.skeleton_embedding.proj_a");
        let factor = 180.0 / (sigma_a * std::f64::consts::PI);
        let mut out = Vec::new();
        for (i, yi) in y.iter().enumerate() {
            for (j, yj) in y.iter().enumerate() {
                let mut e = proj_d.apply(&pe((rho[i] - rho[j]) / sigma_d, div));
                for &x in &knn[j] {
                    let th = angle(sub(s[x], *yj), sub(*yi, *yj)) * factor;
                    for (e, a) in e.iter_mut().zip(proj_a.apply(&pe(th, div))) {
                        *e += a / k_s as f64;
                    }
                }
                out.extend(e);
            }
        }
        out
    }

    /// Multi-head attention of facts §4.3 / spec §3.3–3.4 on row-major `[L, d]` inputs, with
    /// optional per-pair score terms `extra` (`[L·M·d]` already projected) and r^s for E′.
    pub fn attention(
        state: &StateDict,
        layer: &str,
        heads: usize,
        (query, memory, residual): (&[f64], &[f64], &[f64]),
        extra: &[Vec<f64>],
        rs: Option<&[f64]>,
    ) -> (Vec<f64>, Option<Vec<f64>>) {
        let p = |name: &str| lin(state, &format!("{layer}.attention.attention.{name}"));
        let (wq, wk, wv) = (p("proj_q"), p("proj_k"), p("proj_v"));
        let d = wq.b.len();
        let dh = d / heads;
        let rows = |x: &[f64], w: &Lin| -> Vec<Vec<f64>> {
            x.chunks_exact(d).map(|r| w.apply(r)).collect()
        };
        let (q, k, v) = (rows(query, &wq), rows(memory, &wk), rows(memory, &wv));
        let (lq, lm) = (q.len(), k.len());
        let mut o = vec![0f64; lq * d];
        let mut e = rs.map(|_| vec![0f64; lq * d]);
        for h in 0..heads {
            let c = h * dh..(h + 1) * dh;
            for i in 0..lq {
                let qi = &q[i][c.clone()];
                let dot = |x: &[f64]| qi.iter().zip(x).map(|(a, b)| a * b).sum::<f64>();
                let mut s: Vec<f64> = (0..lm)
                    .map(|j| {
                        let mut t = dot(&k[j][c.clone()]);
                        for x in extra {
                            t += dot(&x[(i * lm + j) * d..][c.clone()]);
                        }
                        t / (dh as f64).sqrt()
                    })
                    .collect();
                let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let z: f64 = s
                    .iter_mut()
                    .map(|x| {
                        *x = (*x - m).exp();
                        *x
                    })
                    .sum();
                for (j, a) in s.iter().enumerate() {
                    let a = a / z;
                    for ch in c.clone() {
                        o[i * d + ch] += a * v[j][ch];
                        if let (Some(e), Some(rs)) = (e.as_mut(), rs) {
                            e[i * d + ch] += a * rs[(i * lm + j) * d + ch];
                        }
                    }
                }
            }
        }
        let linear = lin(state, &format!("{layer}.attention.linear"));
        let expand = lin(state, &format!("{layer}.output.expand"));
        let squeeze = lin(state, &format!("{layer}.output.squeeze"));
        let mut out = Vec::with_capacity(lq * d);
        for i in 0..lq {
            let a: Vec<f64> = linear
                .apply(&o[i * d..(i + 1) * d])
                .iter()
                .zip(&residual[i * d..(i + 1) * d])
                .map(|(a, b)| a + b)
                .collect();
            let z = layer_norm(state, &format!("{layer}.attention.norm"), &a);
            let hidden: Vec<f64> = expand.apply(&z).into_iter().map(|x| x.max(0.0)).collect();
            let f: Vec<f64> = squeeze
                .apply(&hidden)
                .iter()
                .zip(&z)
                .map(|(a, b)| a + b)
                .collect();
            out.extend(layer_norm(state, &format!("{layer}.output.norm"), &f));
        }
        (out, e)
    }

    /// A Linear applied to every `d`-row of `x`.
    pub fn rows(state: &StateDict, prefix: &str, x: &[f64], d: usize) -> Vec<f64> {
        let w = lin(state, prefix);
        x.chunks_exact(d).flat_map(|r| w.apply(r)).collect()
    }
}

fn max_err(name: &str, got: &[f32], want: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len(), "{name}: length");
    let e = got
        .iter()
        .zip(want)
        .map(|(&a, &b)| {
            let e = (a as f64 - b).abs() / b.abs().max(1.0);
            if e.is_nan() { f64::INFINITY } else { e }
        })
        .fold(0f64, f64::max);
    println!("  {name:<22} scaled error vs naive f64 {e:.3e}");
    e
}

/// The skeleton-aware parts (r^s, proj_s, E′, cross-attention on X + E′) against a naive f64
/// implementation of spec §3.2–3.4, on the first self and cross blocks of a random model.
#[test]
fn skeleton_blocks_match_naive_spec() {
    let config = skeleton_config();
    let t = &config.transformer;
    assert!(!t.blocks.as_slice().is_empty());
    let state = random_state(&config, 31, 1.0);
    let device = plain_device();
    let model = CoarseHead::load(&config, &state, &device).unwrap();
    let sizes = (20, 18);
    let out = run(&model, &config, sizes, &device).unwrap();
    let d = t.hidden_dim as usize;
    let heads = t.num_heads as usize;
    let div: Vec<f64> = state
        .get("transformer.embedding.embedding.div_term")
        .unwrap()
        .values
        .iter()
        .map(|&v| v as f64)
        .collect();
    let s = &config.skeleton;
    let layer0 = &model.transformer.layers[0];
    let layer1 = &model.transformer.layers[1];
    assert!(!layer0.cross && layer1.cross);

    let mut x0 = Vec::new();
    let mut e0 = Vec::new();
    let mut worst = 0f64;
    for (cloud, n) in [(&out.ref_, sizes.0), (&out.src, sizes.1)] {
        let rs_naive = naive::skeleton_embedding(
            &state,
            &cloud.tokens,
            n,
            s.k_s as usize,
            s.sigma_d as f64,
            s.sigma_a as f64,
            &div,
        );
        let rs = model
            .transformer
            .skeleton_structure_embedding(&cloud.tokens, n)
            .unwrap()
            .unwrap();
        worst = worst.max(max_err("r^s", &values(&rs), &rs_naive));
        // Self block 0 from the reference's in_proj and r^p (both golden-checked paths).
        let x: Vec<f64> = values(&cloud.in_proj).iter().map(|&v| v as f64).collect();
        let rp: Vec<f64> = values(&model.transformer.structure_embedding(&cloud.tokens))
            .iter()
            .map(|&v| v as f64)
            .collect();
        let layer = "transformer.transformer.layers.0";
        let p = naive::rows(
            &state,
            &format!("{layer}.attention.attention.proj_p"),
            &rp,
            d,
        );
        let sp = naive::rows(
            &state,
            &format!("{layer}.attention.attention.proj_s"),
            &rs_naive,
            d,
        );
        let (y, e) = naive::attention(
            &state,
            layer,
            heads,
            (&x, &x, &x),
            &[p, sp],
            Some(&rs_naive),
        );
        worst = worst.max(max_err("self block 0", &values(&cloud.layers[0]), &y));
        let rs_factored = model
            .transformer
            .skeleton_pairs(&cloud.tokens, n)
            .unwrap()
            .unwrap();
        let (_, e_ref) = layer0.forward_self(
            cloud.in_proj.clone(),
            &model.transformer.structure_embedding(&cloud.tokens),
            Some(&rs_factored),
        );
        let e = e.unwrap();
        worst = worst.max(max_err("E′ of block 0", &values(&e_ref.unwrap()), &e));
        x0.push(y);
        e0.push(e);
    }
    // Cross block 1: ref ← Cross(X_ref + E′_ref, X_src + E′_src), then src against the new ref.
    let plus = |a: &[f64], b: &[f64]| -> Vec<f64> { a.iter().zip(b).map(|(a, b)| a + b).collect() };
    let layer = "transformer.transformer.layers.1";
    let (r1, _) = naive::attention(
        &state,
        layer,
        heads,
        (&plus(&x0[0], &e0[0]), &plus(&x0[1], &e0[1]), &x0[0]),
        &[],
        None,
    );
    let (s1, _) = naive::attention(
        &state,
        layer,
        heads,
        (&plus(&x0[1], &e0[1]), &plus(&r1, &e0[0]), &x0[1]),
        &[],
        None,
    );
    worst = worst.max(max_err(
        "cross block 1 ref",
        &values(&out.ref_.layers[1]),
        &r1,
    ));
    worst = worst.max(max_err(
        "cross block 1 src",
        &values(&out.src.layers[1]),
        &s1,
    ));
    assert!(worst <= 1e-4, "skeleton blocks: scaled error {worst:.3e}");
}

/// SEM (spec §2) against a naive f64 implementation: W, S = WᵀP̂, R = WᵀD, F̂_s = WᵀF̂.
#[test]
fn sem_matches_naive_spec() {
    let config = skeleton_config();
    let state = random_state(&config, 41, 1.0);
    let device = plain_device();
    let model = CoarseHead::load(&config, &state, &device).unwrap();
    let sem = model.sem.as_ref().unwrap();
    let c = config.coarse_channels();
    let ns = config.skeleton.num_skeleton as usize;
    let n = 33;
    let (points, feats) = random_cloud(n, c, 5);
    let out = sem
        .forward(&points, tensor2(feats.clone(), [n, c], &device))
        .unwrap();
    let f: Vec<f64> = feats.iter().map(|&v| v as f64).collect();
    let relu = |v: Vec<f64>| -> Vec<f64> { v.into_iter().map(|x| x.max(0.0)).collect() };
    let mut logits = Vec::new();
    for row in f.chunks_exact(c) {
        let h = naive::lin(&state, "sem.mlp.0").apply(row);
        let h = relu(naive::layer_norm(&state, "sem.mlp.1", &h));
        let h = naive::lin(&state, "sem.mlp.3").apply(&h);
        let h = relu(naive::layer_norm(&state, "sem.mlp.4", &h));
        logits.push(naive::lin(&state, "sem.mlp.6").apply(&h));
    }
    let mut w = vec![0f64; n * ns];
    for j in 0..ns {
        let m = logits
            .iter()
            .map(|l| l[j])
            .fold(f64::NEG_INFINITY, f64::max);
        let z: f64 = logits.iter().map(|l| (l[j] - m).exp()).sum();
        for i in 0..n {
            w[i * ns + j] = (logits[i][j] - m).exp() / z;
        }
    }
    let wt = |x: &[f64], cols: usize| -> Vec<f64> {
        let mut out = vec![0f64; ns * cols];
        for i in 0..n {
            for j in 0..ns {
                for k in 0..cols {
                    out[j * cols + k] += w[i * ns + j] * x[i * cols + k];
                }
            }
        }
        out
    };
    let p: Vec<f64> = points.iter().flatten().map(|&v| v as f64).collect();
    let s = wt(&p, 3);
    let dist: Vec<f64> = p
        .chunks_exact(3)
        .map(|pi| {
            s.chunks_exact(3)
                .map(|sj| (0..3).map(|a| (pi[a] - sj[a]).powi(2)).sum::<f64>().sqrt())
                .fold(f64::INFINITY, f64::min)
        })
        .collect();
    let mut worst = max_err("W", &values(&out.weights), &w);
    worst = worst.max(max_err("S", &values(&out.points), &s));
    worst = worst.max(max_err("R", &values(&out.radii), &wt(&dist, 1)));
    worst = worst.max(max_err("F_s", &values(&out.feats), &wt(&f, c)));
    assert!(worst <= 1e-4, "SEM: scaled error {worst:.3e}");
}
