//! The engine's packed GEMM (`speal_core::linalg::gemm`, packing panels in a caller slice)
//! against `matrixmultiply::sgemm` (heap-allocated packing) on the engine's typical shapes:
//! the backbone's KPConv product (`[N, K·C_in] × [K·C_in, C_out]`, 15 kernel points), its
//! unary layers, and the transformer's linear layers and attention products.
//!
//! Prints GFLOP/s of both and their ratio per shape (same run, same thread: only the ratio is
//! meaningful on a loaded machine) and the CPU features the kernel choice sees.

use std::time::Instant;

use criterion::{Criterion, criterion_group, criterion_main};
use speal_core::linalg::gemm::{MODE, PACK_LEN};
use speal_core::linalg::kernels::Kernel;
use speal_core::linalg::{MatMut, MatRef, gemm};

/// (name, m, k, n)
const SHAPES: [(&str, usize, usize, usize); 5] = [
    ("kpconv 20000x960x64", 20_000, 15 * 64, 64),
    ("unary 20000x64x128", 20_000, 64, 128),
    ("kpconv 5000x1920x128", 5_000, 15 * 128, 128),
    ("linear 1000x256x256", 1_000, 256, 256),
    ("attention 256x32x256", 256, 32, 256),
];

fn values(len: usize, seed: u64) -> Vec<f32> {
    let mut s = seed;
    (0..len)
        .map(|_| {
            s = s.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
            ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        })
        .collect()
}

struct Case {
    m: usize,
    k: usize,
    n: usize,
    a: Vec<f32>,
    b: Vec<f32>,
    c: Vec<f32>,
    pack: Vec<f32>,
}

impl Case {
    fn new(m: usize, k: usize, n: usize) -> Case {
        Case {
            m,
            k,
            n,
            a: values(m * k, 1),
            b: values(k * n, 2),
            c: vec![0.0; m * n],
            pack: vec![0.0; PACK_LEN],
        }
    }

    fn engine(&mut self) {
        let a = MatRef::row_major(&self.a, self.m, self.k).unwrap();
        let b = MatRef::row_major(&self.b, self.k, self.n).unwrap();
        let mut c = MatMut::row_major(&mut self.c, self.m, self.n).unwrap();
        assert!(gemm(1.0, a, b, 0.0, &mut c, &mut self.pack));
    }

    #[allow(unsafe_code)]
    fn matrixmultiply(&mut self) {
        let (m, k, n) = (self.m, self.k, self.n);
        // SAFETY: `a` is m × k, `b` k × n and `c` m × n, all row-major and in bounds; `c`
        // aliases neither input.
        unsafe {
            matrixmultiply::sgemm(
                m,
                k,
                n,
                1.0,
                self.a.as_ptr(),
                k as isize,
                1,
                self.b.as_ptr(),
                n as isize,
                1,
                0.0,
                self.c.as_mut_ptr(),
                n as isize,
                1,
            );
        }
    }

    fn flops(&self) -> f64 {
        2.0 * (self.m * self.k * self.n) as f64
    }
}

/// Best of `reps` timings of `f` after one warm-up call, in seconds.
fn best(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn features() -> String {
    #[cfg(target_arch = "x86_64")]
    {
        let f = [
            ("avx2", std::is_x86_feature_detected!("avx2")),
            ("fma", std::is_x86_feature_detected!("fma")),
            ("avx512f", std::is_x86_feature_detected!("avx512f")),
        ];
        f.iter()
            .map(|(n, on)| format!("{n}{}", if *on { "+" } else { "-" }))
            .collect::<Vec<_>>()
            .join(" ")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        String::from(std::env::consts::ARCH)
    }
}

fn bench(c: &mut Criterion) {
    println!(
        "gemm: CPU features {}; engine kernel {:?} ({}×{}), mode {MODE:?}",
        features(),
        Kernel::detect(),
        Kernel::detect().mr(),
        Kernel::detect().nr()
    );
    let mut g = c.benchmark_group("gemm");
    g.sample_size(10);
    for (name, m, k, n) in SHAPES {
        let mut case = Case::new(m, k, n);
        let reps = ((2e9 / case.flops()) as usize).clamp(3, 50);
        let engine = best(reps, || case.engine());
        let mm = best(reps, || case.matrixmultiply());
        let gf = |s: f64| case.flops() / s / 1e9;
        println!(
            "gemm: {name}: engine {:.1} GFLOP/s, matrixmultiply {:.1} GFLOP/s, engine/matrixmultiply {:.2}",
            gf(engine),
            gf(mm),
            mm / engine
        );
        g.bench_function(format!("{name} engine"), |bch| bch.iter(|| case.engine()));
        g.bench_function(format!("{name} matrixmultiply"), |bch| {
            bch.iter(|| case.matrixmultiply())
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
