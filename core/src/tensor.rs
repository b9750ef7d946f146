//! In-place tensor views over blob bytes.

use core::fmt;

use half::f16;
use serde::{Deserialize, Serialize};

/// Highest tensor rank stored in a blob (KPConv weights are rank 3).
pub const MAX_RANK: usize = 4;

/// Element type of a stored tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[repr(u8)]
pub enum DType {
    /// IEEE 754 binary32, little-endian; viewed in place.
    F32 = 0,
    /// IEEE 754 binary16, little-endian; widened to f32 where used.
    F16 = 1,
}

impl DType {
    /// Bytes per element.
    pub const fn size(self) -> usize {
        match self {
            DType::F32 => 4,
            DType::F16 => 2,
        }
    }

    /// Lower-case name ("f32", "f16").
    pub const fn name(self) -> &'static str {
        match self {
            DType::F32 => "f32",
            DType::F16 => "f16",
        }
    }
}

/// A tensor shape of rank `0..=MAX_RANK` (rank 0 is a scalar), PyTorch dimension order.
#[derive(Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shape {
    rank: u8,
    dims: [u32; MAX_RANK],
}

impl Shape {
    /// The scalar shape `[]`.
    pub const SCALAR: Shape = Shape {
        rank: 0,
        dims: [0; MAX_RANK],
    };

    /// A shape from its dimensions; `None` when the rank exceeds [`MAX_RANK`].
    pub const fn new(dims: &[u32]) -> Option<Shape> {
        if dims.len() > MAX_RANK {
            return None;
        }
        let mut out = [0u32; MAX_RANK];
        let mut i = 0;
        while i < dims.len() {
            out[i] = dims[i];
            i += 1;
        }
        Some(Shape {
            rank: dims.len() as u8,
            dims: out,
        })
    }

    /// Rank-1 shape.
    pub const fn d1(a: usize) -> Shape {
        Shape {
            rank: 1,
            dims: [a as u32, 0, 0, 0],
        }
    }

    /// Rank-2 shape.
    pub const fn d2(a: usize, b: usize) -> Shape {
        Shape {
            rank: 2,
            dims: [a as u32, b as u32, 0, 0],
        }
    }

    /// Rank-3 shape.
    pub const fn d3(a: usize, b: usize, c: usize) -> Shape {
        Shape {
            rank: 3,
            dims: [a as u32, b as u32, c as u32, 0],
        }
    }

    /// The dimensions.
    pub fn dims(&self) -> &[u32] {
        &self.dims[..self.rank as usize]
    }

    /// Rank (number of dimensions).
    pub const fn rank(&self) -> usize {
        self.rank as usize
    }

    /// Element count, `None` on overflow or when the stored rank is invalid.
    pub fn numel(&self) -> Option<usize> {
        if self.rank as usize > MAX_RANK {
            return None;
        }
        self.dims()
            .iter()
            .try_fold(1usize, |n, &d| n.checked_mul(d as usize))
    }

    /// Whether the (possibly deserialised) value is a valid shape: rank in range, unused dims 0.
    pub fn is_valid(&self) -> bool {
        (self.rank as usize) <= MAX_RANK && self.dims[self.rank as usize..].iter().all(|&d| d == 0)
    }
}

impl fmt::Debug for Shape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Display::fmt(self, f)
    }
}

impl fmt::Display for Shape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("[")?;
        for (i, d) in self.dims[..(self.rank as usize).min(MAX_RANK)]
            .iter()
            .enumerate()
        {
            if i > 0 {
                f.write_str(", ")?;
            }
            write!(f, "{d}")?;
        }
        f.write_str("]")
    }
}

/// Elements of a tensor, borrowed from the blob.
#[derive(Debug, Clone, Copy)]
pub enum TensorData<'a> {
    /// f32 elements, used in place.
    F32(&'a [f32]),
    /// f16 elements, widened on read.
    F16(&'a [f16]),
}

/// A tensor borrowed in place from a blob: shape plus elements, row-major.
#[derive(Debug, Clone, Copy)]
pub struct TensorView<'a> {
    /// Shape, PyTorch dimension order.
    pub shape: Shape,
    /// Elements.
    pub data: TensorData<'a>,
}

impl<'a> TensorView<'a> {
    /// Element count.
    pub fn len(&self) -> usize {
        match self.data {
            TensorData::F32(d) => d.len(),
            TensorData::F16(d) => d.len(),
        }
    }

    /// Whether the tensor has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Stored element type.
    pub fn dtype(&self) -> DType {
        match self.data {
            TensorData::F32(_) => DType::F32,
            TensorData::F16(_) => DType::F16,
        }
    }

    /// Element `i` as f32 (f16 widened exactly); `None` out of range.
    pub fn get(&self, i: usize) -> Option<f32> {
        match self.data {
            TensorData::F32(d) => d.get(i).copied(),
            TensorData::F16(d) => d.get(i).map(|h| h.to_f32()),
        }
    }

    /// The elements as an in-place f32 slice, when stored as f32.
    pub fn as_f32(&self) -> Option<&'a [f32]> {
        match self.data {
            TensorData::F32(d) => Some(d),
            TensorData::F16(_) => None,
        }
    }

    /// Writes the elements, widened to f32, into `out[..len]`; returns the count, or `None`
    /// when `out` is shorter than the tensor.
    pub fn widen_into(&self, out: &mut [f32]) -> Option<usize> {
        let n = self.len();
        let out = out.get_mut(..n)?;
        match self.data {
            TensorData::F32(d) => out.copy_from_slice(d),
            TensorData::F16(d) => {
                for (o, h) in out.iter_mut().zip(d) {
                    *o = h.to_f32();
                }
            }
        }
        Some(n)
    }

    /// The single element of a scalar (or one-element) tensor.
    pub fn scalar(&self) -> Option<f32> {
        if self.len() == 1 { self.get(0) } else { None }
    }
}
