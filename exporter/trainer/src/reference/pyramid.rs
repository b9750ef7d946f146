//! The pyramid as tensors (facts §1.4, §8 items 14–15).

use burn::tensor::{Device, Int, Tensor, TensorData};
use speal_core::pyramid::{PyramidView, Table};

use super::{ReferenceError, Result};

/// A [`PyramidView`] on a device: stacked points per level (ref rows first) and the neighbour
/// tables as Int tensors, padded with the stacked support count of their level.
#[derive(Debug, Clone)]
pub struct PyramidTensors {
    /// `points[s]` `[N_s, 3]`.
    pub points: Vec<Tensor<2>>,
    /// Reference rows of each level.
    pub n_ref: Vec<usize>,
    /// `neighbors[s]` `[N_s, H]`: queries level s, supports level s.
    pub neighbors: Vec<Tensor<2, Int>>,
    /// `subsampling[s]` `[N_{s+1}, H]`: queries level s+1, supports level s.
    pub subsampling: Vec<Tensor<2, Int>>,
    /// `upsampling[s]` `[N_s, H]`: queries level s, supports level s+1; `None` where the view
    /// left it empty (only entry 0 may be, the backbone never reads it).
    pub upsampling: Vec<Option<Tensor<2, Int>>>,
}

impl PyramidTensors {
    /// Copies `view` onto `device`, checking the table counts, row counts, padding values and
    /// index ranges against the levels.
    pub fn from_view(view: &PyramidView<'_>, device: &Device) -> Result<Self> {
        let l = view.levels.len();
        if l < 2 || view.neighbors.len() != l || view.subsampling.len() + 1 != l {
            return Err(ReferenceError::Pyramid(format!(
                "{l} levels, {} neighbour and {} subsampling tables",
                view.neighbors.len(),
                view.subsampling.len()
            )));
        }
        if view.upsampling.len() + 1 != l {
            return Err(ReferenceError::Pyramid(format!(
                "{l} levels but {} upsampling tables",
                view.upsampling.len()
            )));
        }
        let size = |s: usize| view.levels[s].points.len();
        let mut out = PyramidTensors {
            points: Vec::with_capacity(l),
            n_ref: Vec::with_capacity(l),
            neighbors: Vec::with_capacity(l),
            subsampling: Vec::with_capacity(l - 1),
            upsampling: Vec::with_capacity(l - 1),
        };
        for level in &view.levels {
            let flat: Vec<f32> = level.points.iter().flatten().copied().collect();
            out.points.push(Tensor::from_data(
                TensorData::new(flat, [level.points.len(), 3]),
                device,
            ));
            out.n_ref.push(level.n_ref);
        }
        for s in 0..l {
            let name = format!("neighbors[{s}]");
            out.neighbors
                .push(table(&name, &view.neighbors[s], size(s), size(s), device)?);
        }
        for s in 0..l - 1 {
            let name = format!("subsampling[{s}]");
            out.subsampling.push(table(
                &name,
                &view.subsampling[s],
                size(s + 1),
                size(s),
                device,
            )?);
            let up = &view.upsampling[s];
            out.upsampling.push(if s == 0 && up.indices.is_empty() {
                None
            } else {
                let name = format!("upsampling[{s}]");
                Some(table(&name, up, size(s), size(s + 1), device)?)
            });
        }
        Ok(out)
    }

    /// Number of levels.
    pub fn num_levels(&self) -> usize {
        self.points.len()
    }
}

/// One table as an Int tensor, checked: `rows` query rows, padding = `supports`, every index in
/// `0..=supports`.
fn table(
    name: &str,
    t: &Table<'_>,
    rows: usize,
    supports: usize,
    device: &Device,
) -> Result<Tensor<2, Int>> {
    let err = |what: String| Err(ReferenceError::Pyramid(format!("{name}: {what}")));
    if t.width == 0 || t.indices.len() != rows * t.width {
        return err(format!(
            "{} indices for {rows} rows of width {}",
            t.indices.len(),
            t.width
        ));
    }
    if t.pad as usize != supports {
        return err(format!("padding {} for {supports} supports", t.pad));
    }
    if let Some(bad) = t.indices.iter().find(|&i| i as usize > supports) {
        return err(format!("index {bad} beyond {supports} supports"));
    }
    let values: Vec<i64> = t.indices.iter().map(i64::from).collect();
    Ok(Tensor::from_data(
        TensorData::new(values, [rows, t.width]),
        device,
    ))
}
