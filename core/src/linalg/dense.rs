//! Weight-times-activation products on row-major f32 buffers, with weights read in place from
//! the blob (f32, or f16 widened as the GEMM packs them): PyTorch `Linear` and KPConv weights.

use crate::error::{Error, Result};
#[cfg(doc)]
use crate::linalg::PACK_LEN;
use crate::linalg::{Elem, MatMut, MatRef, gemm};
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

/// `c[m × n] (+)= a[m × k] · W`, with `W` read in place from the blob (f32, or f16 widened as
/// the GEMM packs it). `pack` is the GEMM's packing scratch ([`PACK_LEN`] floats give the full
/// blocking). `c` is row-major with row stride `ldc` (≥ n).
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
    pack: &mut [f32],
) -> Result<()> {
    let a = MatRef::row_major(a, m, k).ok_or(Error::Internal)?;
    let mut cm = MatMut::new(c, m, n, ldc, 1).ok_or(Error::Internal)?;
    let ok = match w.data {
        TensorData::F32(wd) => {
            product(a, weight_view(wd, layout, k, n)?, accumulate, &mut cm, pack)
        }
        TensorData::F16(wd) => {
            product(a, weight_view(wd, layout, k, n)?, accumulate, &mut cm, pack)
        }
    };
    ok.then_some(()).ok_or(Error::Internal)
}

/// The `k × n` view of a stored weight in `layout`.
fn weight_view<T: Elem>(
    wd: &[T],
    layout: WeightLayout,
    k: usize,
    n: usize,
) -> Result<MatRef<'_, T>> {
    match layout {
        WeightLayout::KxN => MatRef::row_major(wd, k, n),
        WeightLayout::NxK { col0, ld } => {
            MatRef::new(wd.get(col0..).ok_or(Error::Internal)?, n, k, ld, 1).map(|v| v.t())
        }
    }
    .ok_or(Error::Internal)
}

fn product<T: Elem>(
    a: MatRef<'_>,
    b: MatRef<'_, T>,
    accumulate: bool,
    c: &mut MatMut<'_>,
    pack: &mut [f32],
) -> bool {
    gemm(1.0, a, b, if accumulate { 1.0 } else { 0.0 }, c, pack)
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
/// `pack` as for [`matmul_weight`].
#[allow(clippy::too_many_arguments)]
pub fn linear(
    x: &[f32],
    rows: usize,
    k: usize,
    weight: &TensorView<'_>,
    bias: &TensorView<'_>,
    n: usize,
    y: &mut [f32],
    pack: &mut [f32],
) -> Result<()> {
    let layout = WeightLayout::NxK { col0: 0, ld: k };
    matmul_weight(x, rows, k, weight, layout, n, y, n, false, pack)?;
    add_bias(y, n, bias)
}
