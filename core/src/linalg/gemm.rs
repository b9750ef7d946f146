//! General matrix product `C ← α·A·B + β·C` on strided f32 views, heap-free on every target.
//!
//! One packed, cache-blocked algorithm (GotoBLAS order) behind one safe entry point, [`gemm`]:
//! `B` is packed by blocks of `kc × nc` into slivers of `NR` columns, `A` (times α) by blocks
//! of `mc × kc` into slivers of `MR` rows, and a micro-kernel ([`super::kernels`]) updates each
//! `MR × NR` tile of `C` in registers. The packing buffers are the caller's: a `pack` slice of
//! [`PACK_LEN`] floats, carved from the arena by the plan of every phase that runs products
//! (with a shorter slice the blocks shrink to fit; below one tile's worth the product runs
//! unpacked, [`gemm_reference`]).
//!
//! **Modes.** Every kernel sums each element in the same order: `β·c` (or `0` when `β = 0`),
//! then one product `(α·a_ip)·b_pj` added per inner index `p`, in increasing `p`, whatever the
//! blocking and the tile width.
//! * [`Mode::Exact`] rounds every product and every sum (no FMA): the bits do not depend on the
//!   kernel, the blocking nor the target. The no_std build uses it on every target, so the
//!   firmware (Cortex-M4F/M7: the 4 × 4 scalar kernel), the no_std host build (x86-64: the
//!   scalar kernel, or AVX2 / AVX-512F when the target enables them at compile time, without
//!   FMA; aarch64: NEON without FMA) and [`gemm_reference`] agree bit for bit.
//! * [`Mode::Fast`] uses fused multiply-adds where the kernel has them: the std build, with the
//!   best kernel of the CPU looked up at run time (`is_x86_feature_detected!`: AVX-512F, else
//!   AVX2 + FMA, else scalar on x86-64; NEON on aarch64; scalar elsewhere and under Miri).
//!   With a kernel that has a fast variant ([`Kernel::has_fast`]: AVX2 + FMA) the order
//!   differs: no pass over `c` before the product; each tile of the first block of the inner
//!   dimension sums its products from zero and writes `β·c + α·acc` (`α·acc` when `β = 0`,
//!   `c` not read), the later blocks add `α·acc`; a row-major `A` is read in place (only a last
//!   sliver of fewer than `MR` rows is packed, zero-padded), and `B` is packed once per
//!   (`nc`, `kc`) block for every row block.
//!
//! `unsafe` is confined to [`super::kernels`]; this module is safe Rust: every view is
//! bounds-checked when it is built and every tile handed to a kernel is a checked slice.

use super::kernels::{Kernel, MAX_MR, MAX_TILE, Sliver, Store};

/// An element type a product's `B` operand may be stored in: f32, or f16 widened as it is
/// packed (the blob's f16 weights, read in place, need no widened copy).
pub trait Elem: Copy + core::fmt::Debug {
    /// The value as f32 (exact: every f16 is an f32).
    fn widen(self) -> f32;
}

impl Elem for f32 {
    #[inline(always)]
    fn widen(self) -> f32 {
        self
    }
}

impl Elem for half::f16 {
    #[inline(always)]
    fn widen(self) -> f32 {
        self.to_f32()
    }
}

/// A read-only strided matrix view: element (i, j) is `data[i·rs + j·cs]`.
#[derive(Debug, Clone, Copy)]
pub struct MatRef<'a, T: Elem = f32> {
    data: &'a [T],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

/// A mutable strided matrix view.
#[derive(Debug)]
pub struct MatMut<'a> {
    data: &'a mut [f32],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

/// Whether every element of a rows × cols view with strides (rs, cs) lies in `len`.
fn fits(len: usize, rows: usize, cols: usize, rs: usize, cs: usize) -> bool {
    if rows == 0 || cols == 0 {
        return true;
    }
    let last = (rows - 1)
        .checked_mul(rs)
        .and_then(|a| (cols - 1).checked_mul(cs).and_then(|b| a.checked_add(b)));
    matches!(last, Some(l) if l < len) && rs <= isize::MAX as usize && cs <= isize::MAX as usize
}

impl<'a, T: Elem> MatRef<'a, T> {
    /// A strided view; `None` when an element would fall outside `data`.
    pub fn new(data: &'a [T], rows: usize, cols: usize, rs: usize, cs: usize) -> Option<Self> {
        fits(data.len(), rows, cols, rs, cs).then_some(MatRef {
            data,
            rows,
            cols,
            rs,
            cs,
        })
    }

    /// A row-major `rows × cols` view of `data[..rows·cols]`.
    pub fn row_major(data: &'a [T], rows: usize, cols: usize) -> Option<Self> {
        Self::new(data, rows, cols, cols, 1)
    }

    /// The transpose (no copy).
    pub fn t(self) -> Self {
        MatRef {
            data: self.data,
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
        }
    }

    /// Rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Columns.
    pub fn cols(&self) -> usize {
        self.cols
    }
}

impl<'a> MatMut<'a> {
    /// A strided mutable view; `None` when an element would fall outside `data`.
    pub fn new(
        data: &'a mut [f32],
        rows: usize,
        cols: usize,
        rs: usize,
        cs: usize,
    ) -> Option<Self> {
        fits(data.len(), rows, cols, rs, cs).then_some(MatMut {
            data,
            rows,
            cols,
            rs,
            cs,
        })
    }

    /// A row-major `rows × cols` view of `data[..rows·cols]`.
    pub fn row_major(data: &'a mut [f32], rows: usize, cols: usize) -> Option<Self> {
        Self::new(data, rows, cols, cols, 1)
    }
}

/// Inner-dimension block (`kc`): rows of a packed `B` block, columns of a packed `A` block.
pub const KC: usize = 256;
/// Row block of `A` (`mc`), a multiple of every kernel's `MR`.
pub const MC: usize = 48;
/// Column block of `B` (`nc`), a multiple of every kernel's `NR`.
pub const NC: usize = 128;
/// Row blocks of a fast-mode product whose `A` is read in place, in multiples of `mc`.
const DIRECT_MC: usize = 4;
/// Floats of the packing scratch [`gemm`] takes at full blocking: `KC · (MC + NC)`.
pub const PACK_LEN: usize = KC * (MC + NC);
/// Bytes of the packing scratch.
pub const PACK_BYTES: usize = PACK_LEN * 4;

/// Floats of packing scratch that give an `m × k × n` product the full blocking with every
/// kernel (at most [`PACK_LEN`]): a plan whose products are small and known sizes it so.
pub const fn pack_floats(m: usize, k: usize, n: usize) -> usize {
    const fn clamp(x: usize, hi: usize) -> usize {
        if x == 0 {
            1
        } else if x > hi {
            hi
        } else {
            x
        }
    }
    // 24 and 32 are multiples of every kernel's MR and NR.
    let mc = round_up(clamp(m, MC), 24);
    let nc = round_up(clamp(n, NC), 32);
    let mc = if mc > MC { MC } else { mc };
    let nc = if nc > NC { NC } else { nc };
    clamp(k, KC).saturating_mul(mc + nc)
}

/// Summation mode (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// No FMA, fixed order: identical bits on every kernel, blocking and target.
    Exact,
    /// Fused multiply-adds where the kernel has them (same order, one rounding per step).
    Fast,
}

/// The mode of this build: [`Mode::Fast`] with `std`, [`Mode::Exact`] without.
pub const MODE: Mode = if cfg!(feature = "std") {
    Mode::Fast
} else {
    Mode::Exact
};

/// Block sizes of one product.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Blocking {
    /// Inner-dimension block.
    pub kc: usize,
    /// Row block (a multiple of the kernel's `MR`).
    pub mc: usize,
    /// Column block (a multiple of the kernel's `NR`).
    pub nc: usize,
}

const fn round_up(x: usize, to: usize) -> usize {
    x.div_ceil(to).saturating_mul(to)
}

impl Blocking {
    /// The largest blocking up to ([`KC`], [`MC`], [`NC`]) whose packed blocks fit in `len`
    /// floats for an `m × k × n` product with `kernel`; `None` below one tile's worth
    /// (`MR + NR` floats).
    pub fn fit(len: usize, m: usize, k: usize, n: usize, kernel: Kernel) -> Option<Blocking> {
        let (mr, nr) = (kernel.mr(), kernel.nr());
        let mut b = Blocking {
            kc: k.clamp(1, KC),
            mc: round_up(m.clamp(1, MC), mr),
            nc: round_up(n.clamp(1, NC), nr),
        };
        while b.floats() > len {
            if b.nc > nr {
                b.nc = round_up(b.nc / 2, nr);
            } else if b.mc > mr {
                b.mc = round_up(b.mc / 2, mr);
            } else if b.kc > 1 {
                b.kc /= 2;
            } else {
                return None;
            }
        }
        Some(b)
    }

    /// Floats of packing scratch the blocking takes.
    pub const fn floats(&self) -> usize {
        self.kc.saturating_mul(self.mc.saturating_add(self.nc))
    }
}

/// `c ← alpha·a·b + beta·c` in this build's [`MODE`] with the best available kernel, the
/// packed blocks in `pack` (its contents on entry do not matter; [`PACK_LEN`] floats give the
/// full blocking). `false` (and nothing computed) when the shapes disagree. With `beta = 0`,
/// `c` is overwritten (NaNs in it are not propagated).
pub fn gemm<T: Elem>(
    alpha: f32,
    a: MatRef<'_>,
    b: MatRef<'_, T>,
    beta: f32,
    c: &mut MatMut<'_>,
    pack: &mut [f32],
) -> bool {
    let kernel = Kernel::detect();
    let blocking = Blocking::fit(pack.len(), a.rows, a.cols, b.cols, kernel);
    gemm_with(kernel, MODE, blocking, alpha, a, b, beta, c, pack)
}

/// [`gemm`] with the kernel, the mode and the blocking chosen by the caller (`None`: the
/// unpacked [`gemm_reference`]). `false` when the shapes disagree, the kernel is not
/// available, or `pack` is shorter than the blocking takes.
#[allow(clippy::too_many_arguments)]
pub fn gemm_with<T: Elem>(
    kernel: Kernel,
    mode: Mode,
    blocking: Option<Blocking>,
    alpha: f32,
    a: MatRef<'_>,
    b: MatRef<'_, T>,
    beta: f32,
    c: &mut MatMut<'_>,
    pack: &mut [f32],
) -> bool {
    if a.cols != b.rows || a.rows != c.rows || b.cols != c.cols || !kernel.available() {
        return false;
    }
    let Some(bl) = blocking else {
        gemm_reference(alpha, &a, &b, beta, c);
        return true;
    };
    let (mr, nr) = (kernel.mr(), kernel.nr());
    if bl.kc == 0
        || bl.mc == 0
        || bl.nc == 0
        || !bl.mc.is_multiple_of(mr)
        || !bl.nc.is_multiple_of(nr)
    {
        return false;
    }
    let Some((apack, rest)) = pack.split_at_mut_checked(bl.kc * bl.mc) else {
        return false;
    };
    let Some(bpack) = rest.get_mut(..bl.kc * bl.nc) else {
        return false;
    };
    if mode == Mode::Fast && kernel.has_fast() {
        return gemm_fast(kernel, bl, alpha, &a, &b, beta, c, apack, bpack);
    }
    scale(beta, c);
    let (m, k, n) = (a.rows, a.cols, b.cols);
    if m == 0 || n == 0 || k == 0 {
        return true;
    }
    let fused = mode == Mode::Fast;
    let mut jc = 0;
    while jc < n {
        let nc = bl.nc.min(n - jc);
        let mut pc = 0;
        while pc < k {
            let kc = bl.kc.min(k - pc);
            pack_b(&b, pc, kc, jc, nc, nr, bpack);
            let mut ic = 0;
            while ic < m {
                let mc = bl.mc.min(m - ic);
                pack_a(alpha, &a, ic, mc, pc, kc, mr, apack);
                if !macro_tile(kernel, fused, kc, (ic, mc), (jc, nc), apack, bpack, c) {
                    return false;
                }
                ic += mc;
            }
            pc += kc;
        }
        jc += nc;
    }
    true
}

/// The fast-mode driver ([`Kernel::run_fast`]): no pass over `c` before the product; the
/// tiles of the first block of the inner dimension start from zero and write `β·c + α·acc`
/// (`α·acc` when `β = 0`, `c` not read), the later blocks add `α·acc`. A row-major `A`
/// (`cs = 1`) is read in place, only a last sliver of fewer than `MR` rows being packed
/// (zero-padded); another `A` is packed block by block. `B` is packed once per (`nc`, `kc`)
/// block and shared by every row block.
#[allow(clippy::too_many_arguments)]
fn gemm_fast<T: Elem>(
    kernel: Kernel,
    bl: Blocking,
    alpha: f32,
    a: &MatRef<'_>,
    b: &MatRef<'_, T>,
    beta: f32,
    c: &mut MatMut<'_>,
    apack: &mut [f32],
    bpack: &mut [f32],
) -> bool {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    if m == 0 || n == 0 {
        return true;
    }
    if k == 0 {
        scale(beta, c);
        return true;
    }
    let (mr, nr) = (kernel.mr(), kernel.nr());
    let direct = a.cs == 1;
    // Read in place, `A` takes no packing scratch: taller row blocks (A block ~L2) reuse each
    // packed `B` sliver over more tiles.
    let mcb = if direct { bl.mc * DIRECT_MC } else { bl.mc };
    let first = if beta == 0.0 {
        Store::Set
    } else if beta == 1.0 {
        Store::Add
    } else {
        Store::Blend(beta)
    };
    let mut tile = [0.0f32; MAX_TILE];
    let mut jc = 0;
    while jc < n {
        let nc = bl.nc.min(n - jc);
        let mut pc = 0;
        while pc < k {
            let kc = bl.kc.min(k - pc);
            pack_b(b, pc, kc, jc, nc, nr, bpack);
            let store = if pc == 0 { first } else { Store::Add };
            let mut ic = 0;
            while ic < m {
                let mc = mcb.min(m - ic);
                let full = if direct { mc / mr } else { 0 };
                if full * mr < mc {
                    let i0 = ic + full * mr;
                    pack_a(1.0, a, i0, ic + mc - i0, pc, kc, mr, apack);
                }
                for (q, bs) in bpack
                    .chunks_exact(kc * nr)
                    .take(nc.div_ceil(nr))
                    .enumerate()
                {
                    let j0 = jc + q * nr;
                    let w = nr.min(jc + nc - j0);
                    for r in 0..mc.div_ceil(mr) {
                        let i0 = ic + r * mr;
                        let h = mr.min(ic + mc - i0);
                        let sliver = if r < full {
                            Sliver {
                                data: &a.data[i0 * a.rs + pc..],
                                rs: a.rs,
                                cs: 1,
                            }
                        } else {
                            let s = (r - full) * kc * mr;
                            Sliver {
                                data: &apack[s..s + kc * mr],
                                rs: 1,
                                cs: mr,
                            }
                        };
                        let ok = if h == mr && w == nr && c.cs == 1 {
                            let off = i0 * c.rs + j0;
                            let ld = c.rs;
                            kernel.run_fast(kc, sliver, bs, &mut c.data[off..], ld, alpha, store)
                        } else {
                            if store != Store::Set {
                                for ii in 0..h {
                                    for jj in 0..w {
                                        tile[ii * nr + jj] =
                                            c.data[(i0 + ii) * c.rs + (j0 + jj) * c.cs];
                                    }
                                }
                            }
                            let ok = kernel.run_fast(kc, sliver, bs, &mut tile, nr, alpha, store);
                            for ii in 0..h {
                                for jj in 0..w {
                                    c.data[(i0 + ii) * c.rs + (j0 + jj) * c.cs] =
                                        tile[ii * nr + jj];
                                }
                            }
                            ok
                        };
                        if !ok {
                            return false;
                        }
                    }
                }
                ic += mc;
            }
            pc += kc;
        }
        jc += nc;
    }
    true
}

/// `c ← beta·c`, or `0` when `beta = 0`.
fn scale(beta: f32, c: &mut MatMut<'_>) {
    if beta == 1.0 {
        return;
    }
    for i in 0..c.rows {
        for j in 0..c.cols {
            let x = &mut c.data[i * c.rs + j * c.cs];
            *x = if beta == 0.0 { 0.0 } else { beta * *x };
        }
    }
}

/// Packs `b[pc..pc+kc, jc..jc+nc]` into slivers of `nr` columns (`kc · nr` floats each, step
/// by step), widened to f32, zero-padding the last sliver.
fn pack_b<T: Elem>(
    b: &MatRef<'_, T>,
    pc: usize,
    kc: usize,
    jc: usize,
    nc: usize,
    nr: usize,
    out: &mut [f32],
) {
    for (q, sliver) in out
        .chunks_exact_mut(kc * nr)
        .take(nc.div_ceil(nr))
        .enumerate()
    {
        let j0 = jc + q * nr;
        let w = nr.min(jc + nc - j0);
        if b.rs == 1 && b.cs != 1 {
            // Contiguous columns (a transposed weight): column by column.
            if w < nr {
                sliver.fill(0.0);
            }
            for jj in 0..w {
                let s = (j0 + jj) * b.cs + pc;
                for (dst, &x) in sliver.chunks_exact_mut(nr).zip(&b.data[s..s + kc]) {
                    dst[jj] = x.widen();
                }
            }
            continue;
        }
        for (p, dst) in sliver.chunks_exact_mut(nr).enumerate() {
            let row = (pc + p) * b.rs;
            if b.cs == 1 {
                for (d, &x) in dst[..w].iter_mut().zip(&b.data[row + j0..row + j0 + w]) {
                    *d = x.widen();
                }
            } else {
                for (jj, d) in dst[..w].iter_mut().enumerate() {
                    *d = b.data[row + (j0 + jj) * b.cs].widen();
                }
            }
            dst[w..].fill(0.0);
        }
    }
}

/// Packs `alpha · a[ic..ic+mc, pc..pc+kc]` into slivers of `mr` rows (`kc · mr` floats each,
/// step by step), zero-padding the last sliver. Contiguous rows (`cs = 1`) are read row by row
/// and contiguous columns (`rs = 1`, a transposed view) step by step.
#[allow(clippy::too_many_arguments)]
fn pack_a(
    alpha: f32,
    a: &MatRef<'_>,
    ic: usize,
    mc: usize,
    pc: usize,
    kc: usize,
    mr: usize,
    out: &mut [f32],
) {
    for (r, sliver) in out
        .chunks_exact_mut(kc * mr)
        .take(mc.div_ceil(mr))
        .enumerate()
    {
        let i0 = ic + r * mr;
        let h = mr.min(ic + mc - i0);
        if a.rs == 1 {
            for (p, dst) in sliver.chunks_exact_mut(mr).enumerate() {
                let s = (pc + p) * a.cs + i0;
                for (d, &x) in dst.iter_mut().zip(&a.data[s..s + h]) {
                    *d = alpha * x;
                }
                dst[h..].fill(0.0);
            }
        } else if a.cs == 1 {
            // The sliver's rows are read side by side (step by step), so that their cache
            // lines are fetched together: row after row, each short run would wait for memory.
            let mut rows: [&[f32]; MAX_MR] = [&[]; MAX_MR];
            for (ii, row) in rows.iter_mut().enumerate().take(h) {
                let s = (i0 + ii) * a.rs + pc;
                *row = &a.data[s..s + kc];
            }
            for (p, dst) in sliver.chunks_exact_mut(mr).enumerate() {
                for (d, row) in dst.iter_mut().zip(&rows[..h]) {
                    *d = alpha * row[p];
                }
                dst[h..].fill(0.0);
            }
        } else {
            for (p, dst) in sliver.chunks_exact_mut(mr).enumerate() {
                let col = (pc + p) * a.cs;
                for (ii, d) in dst[..h].iter_mut().enumerate() {
                    *d = alpha * a.data[(i0 + ii) * a.rs + col];
                }
                dst[h..].fill(0.0);
            }
        }
    }
}

/// Runs the kernel over every tile of the packed blocks: rows `ic..ic+mc`, columns
/// `jc..jc+nc` of `c`. Full tiles of a row-contiguous `c` are updated in place, the others
/// through a local tile.
#[allow(clippy::too_many_arguments)]
fn macro_tile(
    kernel: Kernel,
    fused: bool,
    kc: usize,
    (ic, mc): (usize, usize),
    (jc, nc): (usize, usize),
    apack: &[f32],
    bpack: &[f32],
    c: &mut MatMut<'_>,
) -> bool {
    let (mr, nr) = (kernel.mr(), kernel.nr());
    let mut tile = [0.0f32; MAX_TILE];
    for (q, bs) in bpack
        .chunks_exact(kc * nr)
        .take(nc.div_ceil(nr))
        .enumerate()
    {
        let j0 = jc + q * nr;
        let w = nr.min(jc + nc - j0);
        for (r, as_) in apack
            .chunks_exact(kc * mr)
            .take(mc.div_ceil(mr))
            .enumerate()
        {
            let i0 = ic + r * mr;
            let h = mr.min(ic + mc - i0);
            let ok = if h == mr && w == nr && c.cs == 1 {
                let off = i0 * c.rs + j0;
                let ld = c.rs;
                kernel.run(fused, kc, as_, bs, &mut c.data[off..], ld)
            } else {
                for ii in 0..mr {
                    for jj in 0..nr {
                        tile[ii * nr + jj] = if ii < h && jj < w {
                            c.data[(i0 + ii) * c.rs + (j0 + jj) * c.cs]
                        } else {
                            0.0
                        };
                    }
                }
                let ok = kernel.run(fused, kc, as_, bs, &mut tile, nr);
                for ii in 0..h {
                    for jj in 0..w {
                        c.data[(i0 + ii) * c.rs + (j0 + jj) * c.cs] = tile[ii * nr + jj];
                    }
                }
                ok
            };
            if !ok {
                return false;
            }
        }
    }
    true
}

/// The unpacked product in the exact order (the definition [`Mode::Exact`] matches bit for
/// bit): `c ← beta·c` (`0` when `beta = 0`), then `c_ij += (alpha·a_ip)·b_pj` for increasing
/// `p`. For views whose shapes agree (checked by [`gemm_with`]); used when the packing scratch
/// is shorter than one tile.
pub fn gemm_reference<T: Elem>(
    alpha: f32,
    a: &MatRef<'_>,
    b: &MatRef<'_, T>,
    beta: f32,
    c: &mut MatMut<'_>,
) {
    scale(beta, c);
    for i in 0..c.rows {
        for p in 0..a.cols {
            let av = alpha * a.data[i * a.rs + p * a.cs];
            for j in 0..c.cols {
                c.data[i * c.rs + j * c.cs] += av * b.data[p * b.rs + j * b.cs].widen();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    extern crate std;

    use super::*;

    /// Deterministic values in about [-3, 3], some exactly zero.
    fn values(len: usize, seed: usize) -> [f32; 4096] {
        let mut out = [0.0f32; 4096];
        for (i, x) in out.iter_mut().take(len).enumerate() {
            let h = (i.wrapping_mul(2_654_435_761) ^ seed.wrapping_mul(40_503)) % 1009;
            *x = if h.is_multiple_of(13) {
                0.0
            } else {
                (h as f32 - 504.0) / 167.0
            };
        }
        out
    }

    /// One product case: `a` (m × k) and `b` (k × n) with their own layouts, into a strided `c`.
    struct Case {
        m: usize,
        k: usize,
        n: usize,
        /// `a` stored transposed (k × m, viewed through `MatRef::t`).
        at: bool,
        /// `b` stored transposed (n × k, viewed through `MatRef::t`).
        bt: bool,
        /// Extra row stride of `c` (padding columns).
        pad: usize,
        /// `c` column-major (column stride `m + pad`).
        c_cols: bool,
    }

    const CASES: [Case; 10] = [
        Case {
            m: 1,
            k: 1,
            n: 1,
            at: false,
            bt: false,
            pad: 0,
            c_cols: false,
        },
        Case {
            m: 7,
            k: 130,
            n: 9,
            at: false,
            bt: false,
            pad: 0,
            c_cols: false,
        },
        Case {
            m: 7,
            k: 130,
            n: 9,
            at: false,
            bt: true,
            pad: 3,
            c_cols: false,
        },
        Case {
            m: 33,
            k: 65,
            n: 17,
            at: false,
            bt: false,
            pad: 0,
            c_cols: false,
        },
        Case {
            m: 33,
            k: 65,
            n: 17,
            at: true,
            bt: true,
            pad: 2,
            c_cols: false,
        },
        Case {
            m: 33,
            k: 65,
            n: 17,
            at: true,
            bt: false,
            pad: 1,
            c_cols: true,
        },
        Case {
            m: 3,
            k: 0,
            n: 5,
            at: false,
            bt: false,
            pad: 0,
            c_cols: false,
        },
        Case {
            m: 40,
            k: 3,
            n: 70,
            at: false,
            bt: true,
            pad: 0,
            c_cols: false,
        },
        // Small, with edge tiles on both sides of every kernel: the cases Miri runs.
        Case {
            m: 9,
            k: 5,
            n: 7,
            at: true,
            bt: false,
            pad: 1,
            c_cols: false,
        },
        Case {
            m: 6,
            k: 11,
            n: 5,
            at: false,
            bt: true,
            pad: 0,
            c_cols: true,
        },
    ];

    /// The cases to run: under Miri only the small ones (it interprets every step; the
    /// larger cases took it minutes).
    fn cases() -> impl Iterator<Item = &'static Case> {
        CASES
            .iter()
            .filter(|c| !cfg!(miri) || c.m * c.k * c.n <= 1_000)
    }

    /// Runs `f(a, b, c)` for the case's views, `c` starting at `c0`; returns `c`'s storage.
    fn with_views(
        case: &Case,
        c0: &[f32],
        f: impl FnOnce(MatRef<'_>, MatRef<'_>, &mut MatMut<'_>),
    ) -> [f32; 4096] {
        let (m, k, n) = (case.m, case.k, case.n);
        let a = values(m * k, 1);
        let b = values(k * n, 2);
        let av = if case.at {
            MatRef::row_major(&a, k, m).unwrap().t()
        } else {
            MatRef::row_major(&a, m, k).unwrap()
        };
        let bv = if case.bt {
            MatRef::row_major(&b, n, k).unwrap().t()
        } else {
            MatRef::row_major(&b, k, n).unwrap()
        };
        let mut c = [0.0f32; 4096];
        c[..c0.len()].copy_from_slice(c0);
        let mut cv = if case.c_cols {
            MatMut::new(&mut c, m, n, 1, m + case.pad).unwrap()
        } else {
            MatMut::new(&mut c, m, n, n + case.pad, 1).unwrap()
        };
        f(av, bv, &mut cv);
        c
    }

    /// (i, j) of the case's `c` storage.
    fn c_index(case: &Case, i: usize, j: usize) -> usize {
        if case.c_cols {
            i + j * (case.m + case.pad)
        } else {
            i * (case.n + case.pad) + j
        }
    }

    /// The naive triple loop in f64 against `got`, for alpha = 1.5, beta = 0.5 on `c0`.
    fn check_naive(case: &Case, c0: &[f32], got: &[f32], name: &str) {
        let (m, k, n) = (case.m, case.k, case.n);
        let a = values(m * k, 1);
        let b = values(k * n, 2);
        for i in 0..m {
            for j in 0..n {
                let mut dot = 0.0f64;
                let mut mag = 0.0f64;
                for p in 0..k {
                    let x = if case.at { a[p * m + i] } else { a[i * k + p] } as f64;
                    let y = if case.bt { b[j * k + p] } else { b[p * n + j] } as f64;
                    dot += x * y;
                    mag += (x * y).abs();
                }
                let idx = c_index(case, i, j);
                let want = 1.5 * dot + 0.5 * c0[idx] as f64;
                let g = got[idx] as f64;
                assert!(
                    (g - want).abs() <= 1e-5 * (mag + 1.0),
                    "{name} {m}×{k}×{n} at ({i}, {j}): {g} against the naive {want}"
                );
            }
        }
        // Padding outside the view is untouched.
        let rows = if case.c_cols {
            case.m + case.pad
        } else {
            case.n + case.pad
        };
        let outer = if case.c_cols { n } else { m };
        for o in 0..outer {
            for x in 0..rows {
                let inside = if case.c_cols { x < m } else { x < n };
                if !inside {
                    assert_eq!(
                        got[o * rows + x],
                        c0[o * rows + x],
                        "{name}: padding written"
                    );
                }
            }
        }
    }

    #[test]
    fn shapes_are_checked() {
        let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]; // 2×3
        let w = [1.0, 0.0, 1.0, 0.0, 1.0, 1.0]; // 2×3, used transposed (3×2)
        let mut pack = [0.0f32; 64];
        let mut c = [10.0; 4];
        let ok = gemm(
            1.0,
            MatRef::row_major(&a, 2, 3).unwrap(),
            MatRef::row_major(&w, 2, 3).unwrap().t(),
            1.0,
            &mut MatMut::row_major(&mut c, 2, 2).unwrap(),
            &mut pack,
        );
        assert!(ok);
        assert_eq!(c, [14.0, 15.0, 20.0, 21.0]);
        assert!(MatRef::row_major(&a, 3, 3).is_none());
        let mut c2 = [0.0; 4];
        let bad = gemm(
            1.0,
            MatRef::row_major(&a, 2, 3).unwrap(),
            MatRef::row_major(&w, 2, 3).unwrap(),
            0.0,
            &mut MatMut::row_major(&mut c2, 2, 2).unwrap(),
            &mut pack,
        );
        assert!(!bad);
    }

    #[test]
    fn every_kernel_matches_the_naive_product() {
        let mut pack = [0.0f32; 8192];
        for kernel in Kernel::ALL {
            if !kernel.available() {
                std::println!("gemm: kernel {kernel:?} skipped (not available on this CPU)");
                continue;
            }
            for mode in [Mode::Exact, Mode::Fast] {
                for case in cases() {
                    let c0 = values(4096, 3);
                    let bl = Blocking::fit(pack.len(), case.m, case.k, case.n, kernel);
                    let got = with_views(case, &c0, |a, b, c| {
                        assert!(gemm_with(kernel, mode, bl, 1.5, a, b, 0.5, c, &mut pack));
                    });
                    check_naive(case, &c0, &got, &std::format!("{kernel:?} {mode:?}"));
                }
            }
        }
    }

    #[test]
    fn exact_mode_bits_do_not_depend_on_kernel_or_blocking() {
        let mut pack = [0.0f32; 8192];
        for case in cases() {
            let c0 = values(4096, 4);
            let reference = with_views(case, &c0, |a, b, c| {
                assert!(gemm_with(
                    Kernel::Scalar,
                    Mode::Exact,
                    None,
                    1.5,
                    a,
                    b,
                    0.5,
                    c,
                    &mut []
                ));
            });
            for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
                let fitted = Blocking::fit(pack.len(), case.m, case.k, case.n, kernel).unwrap();
                for bl in core::iter::once(fitted).chain(small_blockings(kernel)) {
                    let got = with_views(case, &c0, |a, b, c| {
                        assert!(gemm_with(
                            kernel,
                            Mode::Exact,
                            Some(bl),
                            1.5,
                            a,
                            b,
                            0.5,
                            c,
                            &mut pack
                        ));
                    });
                    for (x, y) in got.iter().zip(&reference) {
                        assert_eq!(x.to_bits(), y.to_bits(), "{kernel:?} {bl:?}");
                    }
                }
            }
        }
    }

    /// On aarch64 the NEON kernel is in the set every test above runs (the CI runs them under
    /// QEMU's user-mode emulation).
    #[test]
    #[cfg(all(not(miri), target_arch = "aarch64"))]
    fn neon_kernel_is_available_on_aarch64() {
        assert!(Kernel::Neon.available());
        assert_eq!(Kernel::detect(), Kernel::Neon);
    }

    /// The case's `b` view of `data` (k × n, stored transposed when `case.bt`).
    fn b_view<'a, T: Elem>(data: &'a [T], case: &Case) -> MatRef<'a, T> {
        if case.bt {
            MatRef::row_major(data, case.n, case.k).unwrap().t()
        } else {
            MatRef::row_major(data, case.k, case.n).unwrap()
        }
    }

    /// An f16 `B` is widened as it is packed: every kernel, mode and blocking gives the bits of
    /// the same product on the widened f32 copy.
    #[test]
    fn f16_b_matches_its_widened_copy_bit_for_bit() {
        let mut pack = [0.0f32; 8192];
        for case in cases() {
            let (m, k, n) = (case.m, case.k, case.n);
            let a = values(m * k, 1);
            let mut b16 = [half::f16::ZERO; 4096];
            let mut b32 = [0.0f32; 4096];
            for ((h, w), &x) in b16.iter_mut().zip(b32.iter_mut()).zip(&values(k * n, 2)) {
                *h = half::f16::from_f32(x);
                *w = h.to_f32();
            }
            let av = MatRef::row_major(&a, m, k).unwrap();
            for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
                let fitted = Blocking::fit(pack.len(), m, k, n, kernel).unwrap();
                let blockings = core::iter::once(Some(fitted))
                    .chain(small_blockings(kernel).map(Some))
                    .chain(core::iter::once(None));
                for bl in blockings {
                    for mode in [Mode::Exact, Mode::Fast] {
                        let mut got = [[0.0f32; 4096]; 2];
                        for (g, wide) in got.iter_mut().zip([false, true]) {
                            let mut c = values(m * n, 4);
                            let mut cv = MatMut::row_major(&mut c, m, n).unwrap();
                            let ok = if wide {
                                let bv = b_view(&b32, case);
                                gemm_with(kernel, mode, bl, 1.5, av, bv, 0.5, &mut cv, &mut pack)
                            } else {
                                let bv = b_view(&b16, case);
                                gemm_with(kernel, mode, bl, 1.5, av, bv, 0.5, &mut cv, &mut pack)
                            };
                            assert!(ok);
                            *g = c;
                        }
                        for (x, y) in got[0].iter().zip(&got[1]) {
                            assert_eq!(x.to_bits(), y.to_bits(), "{kernel:?} {mode:?} {bl:?}");
                        }
                    }
                }
            }
        }
    }

    /// Blockings of a few tiles, several inner blocks: every blocking path of `kernel`.
    fn small_blockings(kernel: Kernel) -> [Blocking; 3] {
        let (mr, nr) = (kernel.mr(), kernel.nr());
        [
            Blocking {
                kc: 1,
                mc: mr,
                nc: nr,
            },
            Blocking {
                kc: 7,
                mc: 2 * mr,
                nc: 3 * nr,
            },
            Blocking {
                kc: 64,
                mc: mr,
                nc: 4 * nr,
            },
        ]
    }

    #[test]
    fn fast_mode_matches_the_naive_product_at_every_blocking() {
        let mut pack = [0.0f32; 8192];
        for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
            for case in cases() {
                for bl in small_blockings(kernel) {
                    let c0 = values(4096, 5);
                    let got = with_views(case, &c0, |a, b, c| {
                        assert!(gemm_with(
                            kernel,
                            Mode::Fast,
                            Some(bl),
                            1.5,
                            a,
                            b,
                            0.5,
                            c,
                            &mut pack
                        ));
                    });
                    check_naive(case, &c0, &got, &std::format!("{kernel:?} {bl:?}"));
                    // β = 0 overwrites (NaNs in `c` are not read), β = 1 accumulates.
                    let nan = [f32::NAN; 4096];
                    let zero = with_views(case, &nan, |a, b, c| {
                        assert!(gemm_with(
                            kernel,
                            Mode::Fast,
                            Some(bl),
                            1.5,
                            a,
                            b,
                            0.0,
                            c,
                            &mut pack
                        ));
                    });
                    let twice = with_views(case, &got, |a, b, c| {
                        assert!(gemm_with(
                            kernel,
                            Mode::Fast,
                            Some(bl),
                            1.5,
                            a,
                            b,
                            1.0,
                            c,
                            &mut pack
                        ));
                    });
                    for i in 0..case.m {
                        for j in 0..case.n {
                            let idx = c_index(case, i, j);
                            let prod = got[idx] - 0.5 * c0[idx];
                            assert!(
                                (zero[idx] - prod).abs() <= 1e-3 * (1.0 + prod.abs()),
                                "{kernel:?} {bl:?} β = 0 at ({i}, {j}): {}",
                                zero[idx]
                            );
                            let want = got[idx] + prod;
                            assert!(
                                (twice[idx] - want).abs() <= 1e-3 * (1.0 + want.abs()),
                                "{kernel:?} {bl:?} β = 1 at ({i}, {j}): {}",
                                twice[idx]
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn beta_zero_overwrites_and_short_scratch_still_computes() {
        let a = [1.0f32, 2.0, 3.0, 4.0];
        let b = [1.0f32, 0.0, 0.0, 1.0];
        for len in [0usize, 3, 8, 64] {
            let mut pack = [0.0f32; 64];
            let mut c = [f32::NAN; 4];
            assert!(gemm(
                1.0,
                MatRef::row_major(&a, 2, 2).unwrap(),
                MatRef::row_major(&b, 2, 2).unwrap(),
                0.0,
                &mut MatMut::row_major(&mut c, 2, 2).unwrap(),
                &mut pack[..len],
            ));
            assert_eq!(c, a, "scratch of {len}");
        }
        // Zero-sized dimensions: nothing to do, or c scaled when k = 0.
        let mut c = [2.0f32; 4];
        assert!(gemm(
            3.0,
            MatRef::new(&a, 2, 0, 0, 1).unwrap(),
            MatRef::new(&b, 0, 2, 2, 1).unwrap(),
            0.5,
            &mut MatMut::row_major(&mut c, 2, 2).unwrap(),
            &mut [0.0; 64],
        ));
        assert_eq!(c, [1.0; 4]);
        assert!(gemm(
            1.0,
            MatRef::new(&a, 0, 2, 2, 1).unwrap(),
            MatRef::row_major(&b, 2, 2).unwrap(),
            0.0,
            &mut MatMut::new(&mut c, 0, 2, 2, 1).unwrap(),
            &mut [0.0; 64],
        ));
        assert_eq!(c, [1.0; 4]);
    }
}
