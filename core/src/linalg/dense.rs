//! Weight-times-activation products on row-major f32 buffers, with weights read in place from
//! the blob (f32) or widened block by block (f16): PyTorch `Linear` and KPConv weights.

use crate::error::{Error, Result};
use crate::linalg::{MatMut, MatRef, PACK_LEN, gemm};
use crate::tensor::{TensorData, TensorView};

/// How a weight tensor maps the input width `k` to the output width `n`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightLayout {
    /// Row-major `[k, n]` (KPConv `weights` `[K, C_in, C_out]` flattened to `[K·C_in, C_out]`).
    KxN,
    /// Row-major `[n, k]` (PyTorch `Linear.weight`), used transposed. `col0` and `ld` select
    /// columns `col0..col0+k` of a wider `[n, ld]` weight (the split decoder weight).
    NxK {
        /// First input column used.
        col0: usize,
        /// Row length of the stored weight.
        ld: usize,
    },
}

/// Floats of the GEMM scratch of [`matmul_weight`] and [`linear`] for f16 blocks of
/// `widen_floats`: the packing panels ([`PACK_LEN`]) then the f16 widening block.
pub const fn scratch_floats(widen_floats: usize) -> usize {
    PACK_LEN.saturating_add(widen_floats)
}

/// Splits a GEMM scratch ([`scratch_floats`]) into the packing panels (the first [`PACK_LEN`]
/// floats, or all of a shorter slice) and the f16 widening block (the rest).
pub fn split_scratch(scratch: &mut [f32]) -> (&mut [f32], &mut [f32]) {
    let at = PACK_LEN.min(scratch.len());
    scratch.split_at_mut(at)
}

/// `c[m × n] (+)= a[m × k] · W`, with `W` read in place (f32) or widened block by block (f16).
/// `scratch` holds the GEMM's packing panels and the widening block ([`split_scratch`]). `c`
/// is row-major with row stride `ldc` (≥ n).
#[allow(clippy::too_many_arguments)]
pub fn matmul_weight(
    a: &[f32],
    m: usize,
    k: usize,
    w: &TensorView<'_>,
    layout: WeightLayout,
    n: usize,
    c: &mut [f32],
    ldc: usize,
    accumulate: bool,
    scratch: &mut [f32],
) -> Result<()> {
    let (pack, widen) = split_scratch(scratch);
    let beta = if accumulate { 1.0 } else { 0.0 };
    let a = MatRef::row_major(a, m, k).ok_or(Error::Internal)?;
    match w.data {
        TensorData::F32(wd) => {
            let b = match layout {
                WeightLayout::KxN => MatRef::row_major(wd, k, n),
                WeightLayout::NxK { col0, ld } => {
                    MatRef::new(wd.get(col0..).ok_or(Error::Internal)?, n, k, ld, 1).map(|v| v.t())
                }
            }
            .ok_or(Error::Internal)?;
            let mut cm = MatMut::new(c, m, n, ldc, 1).ok_or(Error::Internal)?;
            gemm(1.0, a, b, beta, &mut cm, pack)
                .then_some(())
                .ok_or(Error::Internal)
        }
        TensorData::F16(wd) => {
            let nb = (widen.len() / k.max(1)).clamp(1, n.max(1));
            let mut j0 = 0;
            while j0 < n {
                let j1 = (j0 + nb).min(n);
                let cols = j1 - j0;
                let blk = widen.get_mut(..k * cols).ok_or(Error::Internal)?;
                for r in 0..k {
                    for (jj, j) in (j0..j1).enumerate() {
                        let idx = match layout {
                            WeightLayout::KxN => r * n + j,
                            WeightLayout::NxK { col0, ld } => j * ld + col0 + r,
                        };
                        blk[r * cols + jj] = wd.get(idx).ok_or(Error::Internal)?.to_f32();
                    }
                }
                let b = MatRef::row_major(blk, k, cols).ok_or(Error::Internal)?;
                let tail = c.get_mut(j0..).ok_or(Error::Internal)?;
                let mut cm = MatMut::new(tail, m, cols, ldc, 1).ok_or(Error::Internal)?;
                if !gemm(1.0, a, b, beta, &mut cm, pack) {
                    return Err(Error::Internal);
                }
                j0 = j1;
            }
            Ok(())
        }
    }
}

/// Adds `bias` (length n) to every row of `x[rows × n]`.
pub fn add_bias(x: &mut [f32], n: usize, bias: &TensorView<'_>) -> Result<()> {
    let mut widened = [0.0f32; 256];
    let b: &[f32] = match bias.as_f32() {
        Some(b) => b,
        None if n <= widened.len() => {
            bias.widen_into(&mut widened).ok_or(Error::Internal)?;
            &widened[..n]
        }
        None => {
            for row in x.chunks_exact_mut(n) {
                for (j, v) in row.iter_mut().enumerate() {
                    *v += bias.get(j).ok_or(Error::Internal)?;
                }
            }
            return Ok(());
        }
    };
    let b = b.get(..n).ok_or(Error::Internal)?;
    for row in x.chunks_exact_mut(n) {
        for (v, &bj) in row.iter_mut().zip(b) {
            *v += bj;
        }
    }
    Ok(())
}

/// `y = x Wᵀ + b` for a PyTorch `Linear` (facts §3.2 `mlp`): `x[rows × k]` → `y[rows × n]`;
/// `scratch` as for [`matmul_weight`].
#[allow(clippy::too_many_arguments)]
pub fn linear(
    x: &[f32],
    rows: usize,
    k: usize,
    weight: &TensorView<'_>,
    bias: &TensorView<'_>,
    n: usize,
    y: &mut [f32],
    scratch: &mut [f32],
) -> Result<()> {
    let layout = WeightLayout::NxK { col0: 0, ld: k };
    matmul_weight(x, rows, k, weight, layout, n, y, n, false, scratch)?;
    add_bias(y, n, bias)
}
