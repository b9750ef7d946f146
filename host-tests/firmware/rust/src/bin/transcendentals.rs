//! Guest instructions per call and the error of the single-precision functions on the
//! engine's hot paths — `exp` (softmax, superpoint scores), `atan2` and `sqrt` (structure
//! embedding), `ln` — as libm computes them and as micromath approximates them, on the
//! emulated Cortex-M; `libm::exp` in f64 (the Sinkhorn kernel) for comparison. Errors are
//! relative to libm's f64 function, the maximum over the sweep.
#![no_std]
#![no_main]

#[path = "../board.rs"]
mod board;

use core::hint::black_box;

use cortex_m_rt::entry;
use cortex_m_semihosting::hprintln;
use micromath::F32Ext;

const N: usize = 512;

/// A function under test: name, the two input sweeps, the function and its f64 reference.
type Row<'a> = (
    &'static str,
    &'a [f32; N],
    &'a [f32; N],
    fn(f32, f32) -> f32,
    fn(f64, f64) -> f64,
);

/// Inputs `lo + (hi − lo)·k/N`.
fn sweep(lo: f32, hi: f32) -> [f32; N] {
    core::array::from_fn(|k| lo + (hi - lo) * k as f32 / N as f32)
}

/// Instructions per call of `f` over `xs`, and its largest relative error against `exact`.
fn measure(
    per_tick: f64,
    xs: &[f32; N],
    ys: &[f32; N],
    f: impl Fn(f32, f32) -> f32,
    exact: impl Fn(f64, f64) -> f64,
) -> (f64, f64) {
    let t0 = board::now();
    let mut acc = 0.0f32;
    for (x, y) in xs.iter().zip(ys) {
        acc += f(black_box(*x), black_box(*y));
    }
    let cycles = board::now() - t0;
    black_box(acc);
    let mut worst = 0.0f64;
    for (x, y) in xs.iter().zip(ys) {
        let want = exact(*x as f64, *y as f64);
        let got = f(*x, *y) as f64;
        let rel = libm::fabs(got - want) / libm::fmax(libm::fabs(want), 1e-30);
        worst = libm::fmax(worst, rel);
    }
    (cycles as f64 * per_tick / N as f64, worst)
}

#[entry]
fn main() -> ! {
    let Some(mut p) = cortex_m::Peripherals::take() else {
        board::exit(false)
    };
    let per_tick = board::start_clock(&mut p.SYST);
    let (neg, pos, one) = (sweep(-20.0, 0.0), sweep(1e-3, 100.0), [1.0f32; N]);
    let ang = sweep(-1.0, 1.0);
    let rows: [Row; 9] = [
        (
            "libm::expf",
            &neg,
            &one,
            |x, _| libm::expf(x),
            |x, _| libm::exp(x),
        ),
        (
            "micromath exp",
            &neg,
            &one,
            |x, _| x.exp(),
            |x, _| libm::exp(x),
        ),
        (
            "libm::exp (f64)",
            &neg,
            &one,
            |x, _| libm::exp(x as f64) as f32,
            |x, _| libm::exp(x),
        ),
        ("libm::atan2f", &ang, &pos, libm::atan2f, libm::atan2),
        (
            "micromath atan2",
            &ang,
            &pos,
            |y, x| y.atan2(x),
            libm::atan2,
        ),
        (
            "libm::sqrtf",
            &pos,
            &one,
            |x, _| libm::sqrtf(x),
            |x, _| libm::sqrt(x),
        ),
        (
            "micromath sqrt",
            &pos,
            &one,
            |x, _| x.sqrt(),
            |x, _| libm::sqrt(x),
        ),
        (
            "libm::logf",
            &pos,
            &one,
            |x, _| libm::logf(x),
            |x, _| libm::log(x),
        ),
        (
            "micromath ln",
            &pos,
            &one,
            |x, _| x.ln(),
            |x, _| libm::log(x),
        ),
    ];
    for (name, xs, ys, f, exact) in rows {
        let (per_call, err) = measure(per_tick, xs, ys, f, exact);
        hprintln!(
            "fn {:<16} instructions/call {:>7.1} max relative error {:.2e}",
            name,
            per_call,
            err
        );
    }
    board::exit(true)
}
