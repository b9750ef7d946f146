//! Micro-kernels of the packed GEMM ([`super::gemm`]): each updates one `MR × NR` tile of `C`
//! from a packed `A` sliver (`kc` steps of `MR` values) and a packed `B` sliver (`kc` steps of
//! `NR` values): `C[i][j] ← C[i][j] + Σ_p A[p][i]·B[p][j]`, the sum taken in increasing `p`.
//!
//! Every kernel keeps the same per-element order (the value of `C`, then one product added per
//! `p`); the non-fused variants round each product and each sum (`mul`, then `add`), so all of
//! them give identical bits, whatever the tile width: that is the bit-exact mode. The fused
//! variants (`FUSED = true`) use fused multiply-adds, one rounding per step. The AVX2 kernel
//! also has a fast-mode variant ([`Kernel::run_fast`]): accumulators started at zero, `A` read
//! through strides (a packed sliver or rows of `A` in place), and the tile written back as
//! `β·c + α·acc`, `α·acc` or `c + α·acc` ([`Store`]).
//!
//! | kernel | tile | instructions | chosen |
//! |---|---|---|---|
//! | [`Kernel::Avx512`] | 8 × 32 | AVX-512F (`zmm`) | x86-64: at run time with `std`, by `target_feature` without |
//! | [`Kernel::Avx2`] | 6 × 16 | AVX2 + FMA (`ymm`) | x86-64: at run time with `std`, by `target_feature` without |
//! | [`Kernel::Sse2`] | 6 × 8 | SSE2 (`xmm`), never fused | x86-64 without AVX2 + FMA (the baseline target) |
//! | [`Kernel::Neon`] | 8 × 8 | NEON (`q`) | aarch64 (tested in CI under QEMU user mode) |
//! | [`Kernel::Scalar`] | 4 × 4 | f32 scalar (16 accumulators) | everywhere else (Cortex-M4F/M7, i686, Miri) |
//!
//! This module is the only place of the GEMM allowed `unsafe`: the SIMD kernels read and
//! write through raw pointers, after [`Kernel::run`] has checked every slice length.
#![allow(unsafe_code)]

/// The widest tile any kernel uses (`MR · NR`), the size of the driver's edge-tile buffer.
pub const MAX_TILE: usize = 8 * 32;
/// The most rows of any kernel's tile.
pub const MAX_MR: usize = 8;

/// A micro-kernel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// Portable register-tiled kernel, 4 × 4 (16 accumulators: fits the 32 `s` registers of a
    /// Cortex-M4F/M7 FPU with its `A` and `B` values). Never fused.
    Scalar,
    /// SSE2, 6 × 8 (12 `xmm` accumulators): the x86-64 baseline, so the kernel of a build
    /// for a target without AVX2. Never fused (SSE2 has no FMA).
    Sse2,
    /// AVX2 + FMA, 6 × 16 (12 `ymm` accumulators).
    Avx2,
    /// AVX-512F, 8 × 32 (16 `zmm` accumulators).
    Avx512,
    /// NEON, 8 × 8 (16 `q` accumulators).
    Neon,
}

impl Kernel {
    /// Every kernel, in the order of preference of [`Kernel::detect`] (best last).
    pub const ALL: [Kernel; 5] = [
        Kernel::Scalar,
        Kernel::Neon,
        Kernel::Sse2,
        Kernel::Avx2,
        Kernel::Avx512,
    ];

    /// Tile rows.
    pub const fn mr(self) -> usize {
        match self {
            Kernel::Scalar => 4,
            Kernel::Sse2 | Kernel::Avx2 => 6,
            Kernel::Avx512 | Kernel::Neon => 8,
        }
    }

    /// Tile columns.
    pub const fn nr(self) -> usize {
        match self {
            Kernel::Scalar => 4,
            Kernel::Avx2 => 16,
            Kernel::Avx512 => 32,
            Kernel::Sse2 | Kernel::Neon => 8,
        }
    }

    /// Whether this build can run the kernel on this CPU: with `std`, the x86-64 kernels are
    /// looked up at run time; without, only the kernels the target enables at compile time.
    /// Under Miri only the scalar kernel (Miri does not run these intrinsics).
    pub fn available(self) -> bool {
        match self {
            Kernel::Scalar => true,
            Kernel::Sse2 => cfg!(all(not(miri), target_arch = "x86_64")),
            Kernel::Avx2 => avx2_available(),
            Kernel::Avx512 => avx512_available(),
            Kernel::Neon => cfg!(all(
                not(miri),
                target_arch = "aarch64",
                target_feature = "neon"
            )),
        }
    }

    /// The best kernel available ([`Kernel::available`]).
    pub fn detect() -> Kernel {
        let mut best = Kernel::Scalar;
        for k in Kernel::ALL {
            if k.available() {
                best = k;
            }
        }
        best
    }

    /// Runs the kernel on one tile: `c[i·ldc + j]` for `i < mr`, `j < nr`, with `a` holding
    /// `kc · mr` and `b` `kc · nr` packed values. `false` (nothing done) when a slice is too
    /// short, `ldc < nr`, or the kernel is not [`Kernel::available`].
    pub fn run(
        self,
        fused: bool,
        kc: usize,
        a: &[f32],
        b: &[f32],
        c: &mut [f32],
        ldc: usize,
    ) -> bool {
        let (mr, nr) = (self.mr(), self.nr());
        let ok = kc.checked_mul(mr).is_some_and(|n| a.len() >= n)
            && kc.checked_mul(nr).is_some_and(|n| b.len() >= n)
            && ldc >= nr
            && (mr - 1)
                .checked_mul(ldc)
                .and_then(|n| n.checked_add(nr))
                .is_some_and(|n| c.len() >= n);
        if !ok || !self.available() {
            return false;
        }
        match self {
            Kernel::Scalar => scalar::<4, 4>(kc, a, b, c, ldc),
            Kernel::Sse2 => sse2_run(kc, a, b, c, ldc),
            Kernel::Avx2 => avx2_run(fused, kc, a, b, c, ldc),
            Kernel::Avx512 => avx512_run(fused, kc, a, b, c, ldc),
            Kernel::Neon => neon_run(fused, kc, a, b, c, ldc),
        }
        true
    }
}

/// How a fast-mode tile ([`Kernel::run_fast`]) is written back: the accumulators start at
/// zero and the kernel stores `α·acc` combined with `c` as below.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Store {
    /// `c ← c + α·acc` (a later block of the inner dimension).
    Add,
    /// `c ← α·acc`, `c` never read (the first block with `β = 0`).
    Set,
    /// `c ← β·c + α·acc` (the first block with `β ≠ 0`).
    Blend(f32),
}

/// A sliver of `A` for [`Kernel::run_fast`]: element (i, p) (row `i < MR`, step `p < kc`) is
/// `data[i·rs + p·cs]`: a packed sliver (`rs = 1`, `cs = MR`) or `MR` rows of a row-major `A`
/// read in place (`rs` its row stride, `cs = 1`).
#[derive(Debug, Clone, Copy)]
pub struct Sliver<'a> {
    /// The values.
    pub data: &'a [f32],
    /// Stride between rows.
    pub rs: usize,
    /// Stride between steps.
    pub cs: usize,
}

impl Kernel {
    /// Whether the kernel has a fast-mode variant with zero-started accumulators and strided
    /// `A` ([`Kernel::run_fast`]) on this CPU.
    pub fn has_fast(self) -> bool {
        self == Kernel::Avx2 && self.available()
    }

    /// The fast-mode (fused) tile: `acc = Σ_p a(i, p)·b[p][j]` from zero, then `c` updated by
    /// `store` with `alpha·acc` ([`Store`]), `c[i·ldc + j]` for `i < mr`, `j < nr`. `false`
    /// (nothing done) when `kc = 0`, a slice is too short, `ldc < nr`, or the kernel has no
    /// such variant ([`Kernel::has_fast`]).
    #[allow(clippy::too_many_arguments)]
    pub fn run_fast(
        self,
        kc: usize,
        a: Sliver<'_>,
        b: &[f32],
        c: &mut [f32],
        ldc: usize,
        alpha: f32,
        store: Store,
    ) -> bool {
        let (mr, nr) = (self.mr(), self.nr());
        let a_end = (mr - 1)
            .checked_mul(a.rs)
            .and_then(|x| kc.checked_sub(1)?.checked_mul(a.cs)?.checked_add(x));
        let ok = kc > 0
            && a_end.is_some_and(|e| e < a.data.len())
            && kc.checked_mul(nr).is_some_and(|n| b.len() >= n)
            && ldc >= nr
            && (mr - 1)
                .checked_mul(ldc)
                .and_then(|n| n.checked_add(nr))
                .is_some_and(|n| c.len() >= n);
        if !ok || !self.has_fast() {
            return false;
        }
        avx2_fast_run(kc, a, b, c, ldc, alpha, store);
        true
    }
}

/// The portable kernel: `MR × NR` accumulators in local variables (registers once unrolled),
/// one product rounded and added per step. The caller ([`Kernel::run`]) checked the lengths.
fn scalar<const MR: usize, const NR: usize>(
    kc: usize,
    a: &[f32],
    b: &[f32],
    c: &mut [f32],
    ldc: usize,
) {
    let (Some(a), Some(b)) = (a.get(..kc * MR), b.get(..kc * NR)) else {
        return;
    };
    let (a, _) = a.as_chunks::<MR>();
    let (b, _) = b.as_chunks::<NR>();
    let mut acc = [[0.0f32; NR]; MR];
    for (i, row) in acc.iter_mut().enumerate() {
        if let Some(src) = c.get(i * ldc..i * ldc + NR) {
            row.copy_from_slice(src);
        }
    }
    for (ap, bp) in a.iter().zip(b) {
        for i in 0..MR {
            for j in 0..NR {
                acc[i][j] += ap[i] * bp[j];
            }
        }
    }
    for (i, row) in acc.iter().enumerate() {
        if let Some(dst) = c.get_mut(i * ldc..i * ldc + NR) {
            dst.copy_from_slice(row);
        }
    }
}

#[cfg(all(not(miri), target_arch = "x86_64", feature = "std"))]
fn avx2_available() -> bool {
    std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
}

#[cfg(all(not(miri), target_arch = "x86_64", not(feature = "std")))]
fn avx2_available() -> bool {
    cfg!(all(target_feature = "avx2", target_feature = "fma"))
}

#[cfg(any(miri, not(target_arch = "x86_64")))]
fn avx2_available() -> bool {
    false
}

#[cfg(all(not(miri), target_arch = "x86_64", feature = "std"))]
fn avx512_available() -> bool {
    std::is_x86_feature_detected!("avx512f")
}

#[cfg(all(not(miri), target_arch = "x86_64", not(feature = "std")))]
fn avx512_available() -> bool {
    cfg!(target_feature = "avx512f")
}

#[cfg(any(miri, not(target_arch = "x86_64")))]
fn avx512_available() -> bool {
    false
}

#[cfg(all(not(miri), target_arch = "x86_64"))]
fn sse2_run(kc: usize, a: &[f32], b: &[f32], c: &mut [f32], ldc: usize) {
    // SAFETY: `Kernel::run` checked that `a` holds kc·6 values, `b` kc·8, and that `c` holds
    // 5·ldc + 8 with ldc ≥ 8 (every row of the tile); x86-64 always has SSE2.
    unsafe { x86::sse2_6x8::<false>(kc, a.as_ptr(), b.as_ptr(), c.as_mut_ptr(), ldc) }
}

#[cfg(any(miri, not(target_arch = "x86_64")))]
fn sse2_run(_: usize, _: &[f32], _: &[f32], _: &mut [f32], _: usize) {}

#[cfg(all(not(miri), target_arch = "x86_64"))]
fn avx2_run(fused: bool, kc: usize, a: &[f32], b: &[f32], c: &mut [f32], ldc: usize) {
    // SAFETY: `Kernel::run` checked that `a` holds kc·6 values, `b` kc·16, that `c` holds
    // 5·ldc + 16 with ldc ≥ 16 (every row of the tile), and that the CPU has AVX2 and FMA.
    unsafe {
        if fused {
            x86::avx2_6x16::<true>(kc, a.as_ptr(), b.as_ptr(), c.as_mut_ptr(), ldc);
        } else {
            x86::avx2_6x16::<false>(kc, a.as_ptr(), b.as_ptr(), c.as_mut_ptr(), ldc);
        }
    }
}

#[cfg(all(not(miri), target_arch = "x86_64"))]
fn avx2_fast_run(
    kc: usize,
    a: Sliver<'_>,
    b: &[f32],
    c: &mut [f32],
    ldc: usize,
    alpha: f32,
    store: Store,
) {
    let (mode, beta) = match store {
        Store::Add => (0, 1.0),
        Store::Set => (1, 0.0),
        Store::Blend(beta) => (2, beta),
    };
    // SAFETY: `Kernel::run_fast` checked that kc ≥ 1, that `a` holds element
    // 5·rs + (kc − 1)·cs (the last of the sliver, every offset i·rs + p·cs being at most it),
    // that `b` holds kc·16 values, that `c` holds 5·ldc + 16 with ldc ≥ 16, and that the CPU
    // has AVX2 and FMA.
    unsafe {
        x86::avx2_6x16_fast(
            kc,
            a.data.as_ptr(),
            a.rs,
            a.cs,
            b.as_ptr(),
            c.as_mut_ptr(),
            ldc,
            alpha,
            mode,
            beta,
        );
    }
}

#[cfg(any(miri, not(target_arch = "x86_64")))]
fn avx2_fast_run(_: usize, _: Sliver<'_>, _: &[f32], _: &mut [f32], _: usize, _: f32, _: Store) {}

#[cfg(all(not(miri), target_arch = "x86_64"))]
fn avx512_run(fused: bool, kc: usize, a: &[f32], b: &[f32], c: &mut [f32], ldc: usize) {
    // SAFETY: `Kernel::run` checked that `a` holds kc·8 values, `b` kc·32, that `c` holds
    // 7·ldc + 32 with ldc ≥ 32, and that the CPU has AVX-512F.
    unsafe {
        if fused {
            x86::avx512_8x32::<true>(kc, a.as_ptr(), b.as_ptr(), c.as_mut_ptr(), ldc);
        } else {
            x86::avx512_8x32::<false>(kc, a.as_ptr(), b.as_ptr(), c.as_mut_ptr(), ldc);
        }
    }
}

#[cfg(any(miri, not(target_arch = "x86_64")))]
fn avx2_run(_: bool, _: usize, _: &[f32], _: &[f32], _: &mut [f32], _: usize) {}

#[cfg(any(miri, not(target_arch = "x86_64")))]
fn avx512_run(_: bool, _: usize, _: &[f32], _: &[f32], _: &mut [f32], _: usize) {}

#[cfg(all(not(miri), target_arch = "aarch64", target_feature = "neon"))]
fn neon_run(fused: bool, kc: usize, a: &[f32], b: &[f32], c: &mut [f32], ldc: usize) {
    // SAFETY: `Kernel::run` checked that `a` holds kc·8 values, `b` kc·8, and that `c` holds
    // 7·ldc + 8 with ldc ≥ 8; the target enables NEON.
    unsafe {
        if fused {
            arm::neon_8x8::<true>(kc, a.as_ptr(), b.as_ptr(), c.as_mut_ptr(), ldc);
        } else {
            arm::neon_8x8::<false>(kc, a.as_ptr(), b.as_ptr(), c.as_mut_ptr(), ldc);
        }
    }
}

#[cfg(not(all(not(miri), target_arch = "aarch64", target_feature = "neon")))]
fn neon_run(_: bool, _: usize, _: &[f32], _: &[f32], _: &mut [f32], _: usize) {}

/// One register-tiled kernel per instruction set: an `MR × 2·LANES` tile of two vector
/// accumulators per row, loaded from `c`, one `B` step (two vectors) and `MR` broadcasts of `A`
/// per step, each product rounded then added (`FUSED = false`, the bit-exact mode) or fused
/// (`FUSED = true`), stored back to `c`.
///
/// The generated function's safety contract: `a` valid for `kc·MR` reads, `b` for
/// `kc·2·LANES`, `c` for reads and writes of `c[i·ldc + j]`, `i < MR`, `j < 2·LANES`; the CPU
/// must have the named target features.
#[cfg(all(
    not(miri),
    any(
        target_arch = "x86_64",
        all(target_arch = "aarch64", target_feature = "neon")
    )
))]
macro_rules! tile_kernel {
    (
        $(#[$doc:meta])* $name:ident, $feature:literal, $mr:literal, $lanes:literal,
        $zero:expr, $load:ident, $store:ident, $set1:ident, $add:ident, $mul:ident, $fma:ident
    ) => {
        $(#[$doc])*
        ///
        /// # Safety
        /// That of every kernel of the `tile_kernel!` macro (its documentation).
        #[target_feature(enable = $feature)]
        pub(super) unsafe fn $name<const FUSED: bool>(
            kc: usize,
            a: *const f32,
            b: *const f32,
            c: *mut f32,
            ldc: usize,
        ) {
            // SAFETY: every offset below stays inside the extents the caller guarantees: rows
            // i < MR of `c` at i·ldc + {0, LANES}, step p < kc of `b` at 2·LANES·p + {0, LANES}
            // and of `a` at MR·p + i.
            unsafe {
                let mut acc = [[$zero; 2]; $mr];
                for (i, row) in acc.iter_mut().enumerate() {
                    row[0] = $load(c.add(i * ldc));
                    row[1] = $load(c.add(i * ldc + $lanes));
                }
                for p in 0..kc {
                    let b0 = $load(b.add(2 * $lanes * p));
                    let b1 = $load(b.add(2 * $lanes * p + $lanes));
                    let ap = a.add($mr * p);
                    for (i, row) in acc.iter_mut().enumerate() {
                        let ai = $set1(*ap.add(i));
                        if FUSED {
                            row[0] = $fma(ai, b0, row[0]);
                            row[1] = $fma(ai, b1, row[1]);
                        } else {
                            row[0] = $add(row[0], $mul(ai, b0));
                            row[1] = $add(row[1], $mul(ai, b1));
                        }
                    }
                }
                for (i, row) in acc.iter().enumerate() {
                    $store(c.add(i * ldc), row[0]);
                    $store(c.add(i * ldc + $lanes), row[1]);
                }
            }
        }
    };
}

#[cfg(all(not(miri), target_arch = "x86_64"))]
mod x86 {
    use core::arch::x86_64::*;

    /// `c + a·b`, rounded twice: SSE2 has no FMA, so its kernel's `FUSED` variant is the
    /// unfused one.
    #[inline(always)]
    unsafe fn sse2_fma(a: __m128, b: __m128, c: __m128) -> __m128 {
        // SAFETY: SSE2 is part of x86-64.
        unsafe { _mm_add_ps(c, _mm_mul_ps(a, b)) }
    }

    tile_kernel!(
        /// 6 × 8 tile, two `xmm` accumulators per row (SSE2).
        sse2_6x8, "sse2", 6, 4, _mm_setzero_ps(), _mm_loadu_ps, _mm_storeu_ps, _mm_set1_ps,
        _mm_add_ps, _mm_mul_ps, sse2_fma
    );
    tile_kernel!(
        /// 6 × 16 tile, two `ymm` accumulators per row (AVX2 + FMA).
        avx2_6x16, "avx2,fma", 6, 8, _mm256_setzero_ps(), _mm256_loadu_ps, _mm256_storeu_ps,
        _mm256_set1_ps, _mm256_add_ps, _mm256_mul_ps, _mm256_fmadd_ps
    );
    tile_kernel!(
        /// 8 × 32 tile, two `zmm` accumulators per row (AVX-512F).
        avx512_8x32, "avx512f", 8, 16, _mm512_setzero_ps(), _mm512_loadu_ps, _mm512_storeu_ps,
        _mm512_set1_ps, _mm512_add_ps, _mm512_mul_ps, _mm512_fmadd_ps
    );

    /// 6 × 16 fast-mode tile: twelve `ymm` accumulators started at zero, per step two `B`
    /// loads and six broadcasts of `A` (element (i, p) at `a[i·rsa + p·csa]`), then
    /// `c ← α·acc` (`mode` 1, `c` not read), `c ← β·c + α·acc` (`mode` 2) or `c ← c + α·acc`.
    ///
    /// # Safety
    /// `a` must be valid for reads at `i·rsa + p·csa`, `i < 6`, `p < kc`; `b` for `kc·16`
    /// reads, `c` for reads and writes of `c[i·ldc + j]`, `i < 6`, `j < 16`; the CPU must
    /// support AVX2 and FMA.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn avx2_6x16_fast(
        kc: usize,
        a: *const f32,
        rsa: usize,
        csa: usize,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        alpha: f32,
        mode: u8,
        beta: f32,
    ) {
        // SAFETY: every offset below stays inside the extents the caller guarantees: rows
        // i < 6 of `a` at i·rsa + p·csa for p < kc, step p of `b` at 16·p + {0, 8}, rows
        // i < 6 of `c` at i·ldc + {0, 8} (8 lanes each).
        unsafe {
            let rows = [
                a,
                a.add(rsa),
                a.add(2 * rsa),
                a.add(3 * rsa),
                a.add(4 * rsa),
                a.add(5 * rsa),
            ];
            let mut acc = [[_mm256_setzero_ps(); 2]; 6];
            let mut bp = b;
            let mut off = 0;
            for _ in 0..kc {
                let b0 = _mm256_loadu_ps(bp);
                let b1 = _mm256_loadu_ps(bp.add(8));
                for (row, ap) in acc.iter_mut().zip(rows) {
                    let ai = _mm256_broadcast_ss(&*ap.add(off));
                    row[0] = _mm256_fmadd_ps(ai, b0, row[0]);
                    row[1] = _mm256_fmadd_ps(ai, b1, row[1]);
                }
                bp = bp.add(16);
                off += csa;
            }
            let va = _mm256_set1_ps(alpha);
            let vb = _mm256_set1_ps(beta);
            for (i, row) in acc.iter().enumerate() {
                for (h, &x) in row.iter().enumerate() {
                    let dst = c.add(i * ldc + 8 * h);
                    let y = match mode {
                        1 => _mm256_mul_ps(va, x),
                        2 => _mm256_fmadd_ps(vb, _mm256_loadu_ps(dst), _mm256_mul_ps(va, x)),
                        _ => _mm256_fmadd_ps(va, x, _mm256_loadu_ps(dst)),
                    };
                    _mm256_storeu_ps(dst, y);
                }
            }
        }
    }
}

#[cfg(all(not(miri), target_arch = "aarch64", target_feature = "neon"))]
mod arm {
    use core::arch::aarch64::*;

    /// `c + a·b` in one rounding (NEON's operand order is accumulator first).
    #[inline(always)]
    unsafe fn neon_fma(a: float32x4_t, b: float32x4_t, c: float32x4_t) -> float32x4_t {
        // SAFETY: NEON is enabled on this target.
        unsafe { vfmaq_f32(c, b, a) }
    }

    tile_kernel!(
        /// 8 × 8 tile, two `q` accumulators per row (NEON).
        neon_8x8, "neon", 8, 4, vdupq_n_f32(0.0), vld1q_f32, vst1q_f32, vdupq_n_f32,
        vaddq_f32, vmulq_f32, neon_fma
    );
}
