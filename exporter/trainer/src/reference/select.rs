//! Discrete selections on burn tensors with fixed tie rules, the rules of the engine's
//! matching and registration stages: exact ties go to the lower index, NaN ranks last.
//!
//! burn's sorts are unstable (exact ties come out in any order) and order by `total_cmp`
//! (NaN beyond ±∞, −0 before +0); the sorted runs of equal values are put back in index
//! order and NaN entries moved to the end.

use burn::tensor::{Bool, DType, Device, Int, Tensor, TensorCreationOptions, TensorData};

use super::{ReferenceError, Result};

/// The values of a float tensor as f32 (any float dtype).
pub(crate) fn read_f32<const D: usize>(t: Tensor<D>, what: &str) -> Result<Vec<f32>> {
    t.try_into_vec_as::<f32>()
        .map_err(|e| ReferenceError::Read(format!("{what}: {e:?}")))
}

/// The values of a float tensor as f64 (any float dtype).
pub(crate) fn read_f64<const D: usize>(t: Tensor<D>, what: &str) -> Result<Vec<f64>> {
    t.try_into_vec_as::<f64>()
        .map_err(|e| ReferenceError::Read(format!("{what}: {e:?}")))
}

/// The values of an Int tensor.
pub(crate) fn read_i64<const D: usize>(t: Tensor<D, Int>, what: &str) -> Result<Vec<i64>> {
    t.try_into_vec_as::<i64>()
        .map_err(|e| ReferenceError::Read(format!("{what}: {e:?}")))
}

/// The values of a Bool tensor.
pub(crate) fn read_bool<const D: usize>(t: Tensor<D, Bool>, what: &str) -> Result<Vec<bool>> {
    Ok(read_i64(t.int(), what)?
        .into_iter()
        .map(|v| v != 0)
        .collect())
}

/// An f32 tensor of `shape` from host values.
pub(crate) fn tensor_f32<const D: usize>(
    values: Vec<f32>,
    shape: [usize; D],
    device: &Device,
) -> Tensor<D> {
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// An f64 tensor of `shape` from host values.
pub(crate) fn tensor_f64<const D: usize>(
    values: Vec<f64>,
    shape: [usize; D],
    device: &Device,
) -> Tensor<D> {
    let options = TensorCreationOptions::new(device.clone()).with_dtype(DType::F64);
    Tensor::from_data(TensorData::new(values, shape), options)
}

/// An Int tensor of `shape` from host indices.
pub(crate) fn tensor_int<const D: usize>(
    values: Vec<i64>,
    shape: [usize; D],
    device: &Device,
) -> Tensor<D, Int> {
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// A Bool tensor of `shape` from host flags.
pub(crate) fn tensor_bool<const D: usize>(
    values: Vec<bool>,
    shape: [usize; D],
    device: &Device,
) -> Tensor<D, Bool> {
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// One sorted line `(values, indices)` in canonical order: each run of equal values by
/// ascending index, NaN entries last by ascending index.
fn canonical(values: &[f32], indices: &[i64]) -> Vec<(f32, u32)> {
    let mut out: Vec<(f32, u32)> = Vec::with_capacity(values.len());
    let mut nan: Vec<u32> = Vec::new();
    for (&v, &i) in values.iter().zip(indices) {
        if v.is_nan() {
            nan.push(i as u32);
        } else {
            out.push((v, i as u32));
        }
    }
    let mut start = 0;
    while start < out.len() {
        let mut end = start + 1;
        while end < out.len() && out[end].0 == out[start].0 {
            end += 1;
        }
        out[start..end].sort_unstable_by_key(|p| p.1);
        start = end;
    }
    nan.sort_unstable();
    out.extend(nan.into_iter().map(|i| (f32::NAN, i)));
    out
}

/// The `min(k, n)` largest entries of `x` `[n]`, descending, exact ties by ascending index,
/// NaN last: `(index, value)`.
pub(crate) fn largest(x: Tensor<1>, k: usize) -> Result<Vec<(u32, f32)>> {
    let (values, indices) = x.sort_descending_with_indices(0);
    let values = read_f32(values, "sorted scores")?;
    let indices = read_i64(indices, "sort indices")?;
    Ok(canonical(&values, &indices)
        .into_iter()
        .take(k)
        .map(|(v, i)| (i, v))
        .collect())
}

/// For every row of `x` `[r, n]`, the indices of its `min(k, n)` smallest entries, ascending,
/// exact ties by ascending index, NaN last (`r × min(k, n)` row-major).
pub(crate) fn smallest_per_row(x: Tensor<2>, k: usize) -> Result<Vec<u32>> {
    let [_, n] = x.dims();
    let (values, indices) = x.sort_with_indices(1);
    let values = read_f32(values, "sorted keys")?;
    let indices = read_i64(indices, "sort indices")?;
    let take = k.min(n);
    let mut out = Vec::new();
    if n == 0 {
        return Ok(out);
    }
    for (v, i) in values.chunks_exact(n).zip(indices.chunks_exact(n)) {
        out.extend(canonical(v, i).into_iter().take(take).map(|(_, i)| i));
    }
    Ok(out)
}

/// The index of the first minimum of `x` `[r, n]` along `dim` (exact ties: the first), as a
/// tensor with `dim` reduced to 1. A line of NaN only gives its length.
pub(crate) fn first_argmin(x: Tensor<2>, dim: usize) -> Tensor<2, Int> {
    let shape = x.dims();
    let min = x.clone().min_dim(dim).expand(shape);
    let hit = x.equal(min);
    hit.int().cumsum(dim).equal_elem(0).int().sum_dim(dim)
}

/// Whether each entry of `x` `[p, a, b]` is among the `k` largest of its line along `dim`
/// (1 or 2), exact ties to the lower index: an entry is in when fewer than `k` entries of its
/// line are greater or equal at a lower index. `k = 0` selects nothing.
pub(crate) fn top_k_mask(x: Tensor<3>, k: usize, dim: usize) -> Tensor<3, Bool> {
    let shape = x.dims();
    let k = k.min(shape[dim]);
    if k == 0 {
        return Tensor::<3, Int>::zeros(shape, &x.device()).equal_elem(1);
    }
    let kth = x.clone().topk(k, dim).narrow(dim, k - 1, 1).expand(shape);
    let greater = x.clone().greater(kth.clone());
    let equal = x.equal(kth);
    let ahead = greater.clone().int().sum_dim(dim).expand(shape);
    let rank = equal.clone().int().cumsum(dim) + ahead;
    greater.bool_or(equal.bool_and(rank.lower_equal_elem(k as i64)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::plain_device;

    #[test]
    fn ties_go_to_the_lower_index_and_nan_last() {
        let d = plain_device();
        let x = tensor_f32(vec![0.5, f32::NAN, 0.7, 0.5, -0.0, 0.7, 0.0, 0.5], [8], &d);
        let got = largest(x, 6).unwrap();
        let idx: Vec<u32> = got.iter().map(|p| p.0).collect();
        assert_eq!(idx, [2, 5, 0, 3, 7, 4]);
        let x = tensor_f32(vec![3.0, 1.0, 2.0, 1.0, 2.0, 2.0, 2.0, 0.0], [2, 4], &d);
        assert_eq!(smallest_per_row(x, 3).unwrap(), [1, 3, 2, 3, 0, 1]);
        let x = tensor_f32(vec![3.0, 1.0, 1.0, 2.0, 1.0, 0.0], [3, 2], &d);
        let a = read_i64(first_argmin(x.clone(), 0), "argmin").unwrap();
        assert_eq!(a, [1, 2]);
        let a = read_i64(first_argmin(x, 1), "argmin").unwrap();
        assert_eq!(a, [1, 0, 1]);
    }

    #[test]
    fn top_k_mask_follows_the_tie_rule() {
        let d = plain_device();
        let x = tensor_f32(vec![1.0, 2.0, 2.0, 2.0, 0.0, 3.0, 3.0, 1.0], [1, 2, 4], &d);
        let rows = read_bool(top_k_mask(x.clone(), 2, 2), "mask").unwrap();
        assert_eq!(rows, [false, true, true, false, false, true, true, false]);
        let cols = read_bool(top_k_mask(x.clone(), 1, 1), "mask").unwrap();
        assert_eq!(cols, [true, false, false, true, false, true, true, false]);
        let none = read_bool(top_k_mask(x, 0, 2), "mask").unwrap();
        assert!(none.iter().all(|&m| !m));
    }
}
