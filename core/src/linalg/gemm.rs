//! General matrix product `C ← α·A·B + β·C` on strided f32 views.
//!
//! Two kernels behind one safe entry point:
//! * without `std` (firmware): [`gemm_portable`], safe Rust, heap-free, row-blocked so that the
//!   innermost loop runs over contiguous output columns;
//! * with `std` (host): `matrixmultiply::sgemm` (packed, cache-blocked, AVX2/AVX-512 FMA picked
//!   at run time). It takes raw pointers and allocates its packing buffers on the heap, so it is
//!   a host-only choice. This is the second module allowed `unsafe` (after the C ABI): every
//!   view is bounds-checked when it is built, and the call only passes pointers of checked views.
#![cfg_attr(feature = "std", allow(unsafe_code))]

/// A read-only strided matrix view: element (i, j) is `data[i·rs + j·cs]`.
#[derive(Debug, Clone, Copy)]
pub struct MatRef<'a> {
    data: &'a [f32],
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

impl<'a> MatRef<'a> {
    /// A strided view; `None` when an element would fall outside `data`.
    pub fn new(data: &'a [f32], rows: usize, cols: usize, rs: usize, cs: usize) -> Option<Self> {
        fits(data.len(), rows, cols, rs, cs).then_some(MatRef {
            data,
            rows,
            cols,
            rs,
            cs,
        })
    }

    /// A row-major `rows × cols` view of `data[..rows·cols]`.
    pub fn row_major(data: &'a [f32], rows: usize, cols: usize) -> Option<Self> {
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

/// `c ← alpha·a·b + beta·c`; `false` (and nothing computed) when the shapes disagree.
/// With `beta = 0`, `c` is overwritten (NaNs in it are not propagated).
pub fn gemm(alpha: f32, a: MatRef<'_>, b: MatRef<'_>, beta: f32, c: &mut MatMut<'_>) -> bool {
    if a.cols != b.rows || a.rows != c.rows || b.cols != c.cols {
        return false;
    }
    if c.rows == 0 || c.cols == 0 {
        return true;
    }
    if a.cols == 0 {
        for i in 0..c.rows {
            for j in 0..c.cols {
                let x = &mut c.data[i * c.rs + j * c.cs];
                *x = if beta == 0.0 { 0.0 } else { beta * *x };
            }
        }
        return true;
    }
    run(alpha, &a, &b, beta, c);
    true
}

#[cfg(feature = "std")]
fn run(alpha: f32, a: &MatRef<'_>, b: &MatRef<'_>, beta: f32, c: &mut MatMut<'_>) {
    // SAFETY: all three views were bounds-checked at construction (`fits`): every index
    // i·rs + j·cs for i < rows, j < cols lies inside its slice, strides fit in isize, and `c`
    // is borrowed mutably, so it aliases neither `a` nor `b`.
    unsafe {
        matrixmultiply::sgemm(
            a.rows,
            a.cols,
            b.cols,
            alpha,
            a.data.as_ptr(),
            a.rs as isize,
            a.cs as isize,
            b.data.as_ptr(),
            b.rs as isize,
            b.cs as isize,
            beta,
            c.data.as_mut_ptr(),
            c.rs as isize,
            c.cs as isize,
        );
    }
}

#[cfg(not(feature = "std"))]
fn run(alpha: f32, a: &MatRef<'_>, b: &MatRef<'_>, beta: f32, c: &mut MatMut<'_>) {
    gemm_portable(alpha, a, b, beta, c);
}

/// The heap-free kernel: `c ← alpha·a·b + beta·c` for views whose shapes agree (checked by
/// [`gemm`]). Blocks of `KB` inner indices keep a panel of `b` in cache while each row of `c`
/// is updated column-contiguously.
pub fn gemm_portable(alpha: f32, a: &MatRef<'_>, b: &MatRef<'_>, beta: f32, c: &mut MatMut<'_>) {
    const KB: usize = 64;
    for i in 0..c.rows {
        for j in 0..c.cols {
            let x = &mut c.data[i * c.rs + j * c.cs];
            *x = if beta == 0.0 { 0.0 } else { beta * *x };
        }
    }
    let mut p0 = 0;
    while p0 < a.cols {
        let p1 = (p0 + KB).min(a.cols);
        for i in 0..c.rows {
            for p in p0..p1 {
                let av = alpha * a.data[i * a.rs + p * a.cs];
                if av == 0.0 {
                    continue;
                }
                for j in 0..c.cols {
                    c.data[i * c.rs + j * c.cs] += av * b.data[p * b.rs + j * b.cs];
                }
            }
        }
        p0 = p1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_product_with_transpose_and_strides() {
        let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]; // 2×3
        let w = [1.0, 0.0, 1.0, 0.0, 1.0, 1.0]; // 2×3, used transposed (3×2)
        let mut c = [10.0; 4];
        let ok = gemm(
            1.0,
            MatRef::row_major(&a, 2, 3).unwrap(),
            MatRef::row_major(&w, 2, 3).unwrap().t(),
            1.0,
            &mut MatMut::row_major(&mut c, 2, 2).unwrap(),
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
        );
        assert!(!bad);
    }

    #[test]
    fn portable_kernel_matches_the_entry_point() {
        let (m, k, n) = (7, 130, 9);
        let a: [f32; 7 * 130] = core::array::from_fn(|i| ((i * 37 % 101) as f32 - 50.0) / 17.0);
        let b: [f32; 130 * 9] = core::array::from_fn(|i| ((i * 53 % 97) as f32 - 48.0) / 13.0);
        let mut c1 = [0.5f32; 7 * 9];
        let mut c2 = c1;
        let av = MatRef::row_major(&a, m, k).unwrap();
        let bv = MatRef::row_major(&b, k, n).unwrap();
        assert!(gemm(
            2.0,
            av,
            bv,
            1.0,
            &mut MatMut::row_major(&mut c1, m, n).unwrap()
        ));
        gemm_portable(
            2.0,
            &av,
            &bv,
            1.0,
            &mut MatMut::row_major(&mut c2, m, n).unwrap(),
        );
        for (x, y) in c1.iter().zip(&c2) {
            assert!((x - y).abs() <= 1e-4 * y.abs().max(1.0), "{x} vs {y}");
        }
        // Both against a naive triple loop in f64 (without `std` the entry point is the
        // portable kernel, so the comparison above is with itself).
        for i in 0..m {
            for j in 0..n {
                let dot: f64 = (0..k)
                    .map(|p| a[i * k + p] as f64 * b[p * n + j] as f64)
                    .sum();
                let want = 2.0 * dot + 0.5;
                for (name, c) in [("entry point", &c1), ("portable kernel", &c2)] {
                    let got = c[i * n + j] as f64;
                    assert!(
                        (got - want).abs() <= 1e-5 * want.abs().max(1.0),
                        "{name} at ({i}, {j}): {got} against the naive {want}"
                    );
                }
            }
        }
    }
}
