//! Criterion benchmarks of speal-core (`cargo bench -p speal-benches`), with the shared inputs
//! of `../shared/data/bench` and the FLOP counts used to report throughput.

use std::path::PathBuf;

use speal_core::ModelConfig;
use speal_core::pyramid::PyramidView;

/// `../shared/data/bench/<name>`.
pub fn bench_data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/bench")
        .join(name)
}

/// The benchmark pair (ref, src) as f32 points.
pub fn bench_pair() -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let load = |n: &str| {
        speal_exporter::cloud::read_cloud(&bench_data(n))
            .expect("bench data")
            .points
    };
    (load("ref.npy"), load("src.npy"))
}

/// Multiply-add FLOPs (2 per MAC) of the backbone's matrix products on `pyr`, counted as the
/// official implementation performs them: per KPConv the dense neighbour–kernel product
/// (queries · width · K · C_in) and the weight product (queries · K · C_in · C_out); per linear
/// layer rows · in · out.
pub fn backbone_flops(config: &ModelConfig, pyr: &PyramidView<'_>) -> (f64, f64) {
    let l = config.num_stages();
    let k = config.backbone.kernel_size as f64;
    let n = |s: usize| pyr.levels[s].points.len() as f64;
    let (mut kp, mut lin) = (0.0, 0.0);
    let mut kpconv = |q: f64, width: usize, cin: f64, cout: f64| {
        kp += 2.0 * q * width as f64 * k * cin + 2.0 * q * k * cin * cout;
    };
    let mut linear = |rows: f64, i: f64, o: f64| lin += 2.0 * rows * i * o;
    let c = |s: usize| config.stage_channels(s) as f64;
    let init = config.backbone.init_dim as f64;
    kpconv(
        n(0),
        pyr.neighbors[0].width,
        config.backbone.input_dim as f64,
        init,
    );
    // Residual block: unary1 on supports, KPConv, unary2, optional shortcut projection.
    let mut residual = |ns: f64,
                        nq: f64,
                        width: usize,
                        cin: f64,
                        cout: f64,
                        kpc: &mut dyn FnMut(f64, usize, f64, f64)| {
        let mid = cout / 4.0;
        linear(ns, cin, mid);
        kpc(nq, width, mid, mid);
        linear(nq, mid, cout);
        if cin != cout {
            linear(nq, cin, cout);
        }
    };
    residual(n(0), n(0), pyr.neighbors[0].width, init, c(0), &mut kpconv);
    for s in 1..l {
        residual(
            n(s - 1),
            n(s),
            pyr.subsampling[s - 1].width,
            c(s - 1),
            c(s - 1),
            &mut kpconv,
        );
        residual(
            n(s),
            n(s),
            pyr.neighbors[s].width,
            c(s - 1),
            c(s),
            &mut kpconv,
        );
        residual(n(s), n(s), pyr.neighbors[s].width, c(s), c(s), &mut kpconv);
    }
    for s in (1..l - 1).rev() {
        let out = if s == 1 {
            config.backbone.output_dim as f64
        } else {
            c(s)
        };
        linear(n(s), c(s + 1) + c(s), out);
    }
    (kp, lin)
}
