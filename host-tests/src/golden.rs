//! Reading the shared golden cases (`../shared/golden/<case>/*.npz`, `np.savez_compressed`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use speal_core::input::Point;
use speal_core::pyramid::{Level, PyramidView, Table};

/// An array of a golden file.
#[derive(Debug, Clone)]
pub struct Array {
    /// Shape.
    pub shape: Vec<usize>,
    /// Values, widened: floats as f32, integers as i64, bools as 0/1 i64.
    pub data: Data,
}

/// Element storage.
#[derive(Debug, Clone)]
pub enum Data {
    /// float32 arrays.
    F32(Vec<f32>),
    /// int64 and bool arrays.
    I64(Vec<i64>),
}

impl Array {
    /// The values of a float32 array.
    pub fn f32(&self) -> &[f32] {
        match &self.data {
            Data::F32(v) => v,
            Data::I64(_) => panic!("not a float array"),
        }
    }

    /// The values of an int64 or bool array.
    pub fn i64(&self) -> &[i64] {
        match &self.data {
            Data::I64(v) => v,
            Data::F32(_) => panic!("not an integer array"),
        }
    }
}

/// All arrays of one `.npz` file.
#[derive(Debug, Clone)]
pub struct Npz {
    /// Arrays by name.
    pub arrays: BTreeMap<String, Array>,
}

impl Npz {
    /// Loads every array of `path`.
    pub fn load(path: &Path) -> Npz {
        let mut archive =
            npyz::npz::NpzArchive::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let names: Vec<String> = archive.array_names().map(str::to_owned).collect();
        let mut arrays = BTreeMap::new();
        for name in names {
            let npy = archive.by_name(&name).unwrap().unwrap();
            let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
            let fortran = npy.order() == npyz::Order::Fortran;
            let descr = npy
                .dtype()
                .descr()
                .trim_matches(|c| c == '\'' || c == '"')
                .to_owned();
            let data = match descr.as_str() {
                "<f4" => Data::F32(npy.into_vec::<f32>().unwrap()),
                "<i8" => Data::I64(npy.into_vec::<i64>().unwrap()),
                "|b1" => Data::I64(
                    npy.into_vec::<bool>()
                        .unwrap()
                        .into_iter()
                        .map(i64::from)
                        .collect(),
                ),
                other => panic!("{name}: unsupported dtype {other}"),
            };
            let data = if fortran {
                match data {
                    Data::F32(v) => Data::F32(c_order(&v, &shape)),
                    Data::I64(v) => Data::I64(c_order(&v, &shape)),
                }
            } else {
                data
            };
            arrays.insert(name, Array { shape, data });
        }
        Npz { arrays }
    }

    /// Array `name`.
    pub fn get(&self, name: &str) -> &Array {
        self.arrays
            .get(name)
            .unwrap_or_else(|| panic!("no array {name}"))
    }
}

/// Reorders column-major (Fortran) elements of `shape` into row-major order.
fn c_order<T: Copy>(v: &[T], shape: &[usize]) -> Vec<T> {
    let n = v.len();
    let mut out = Vec::with_capacity(n);
    let mut idx = vec![0usize; shape.len()];
    for _ in 0..n {
        // Fortran offset of the current row-major multi-index.
        let mut off = 0;
        let mut stride = 1;
        for (d, &i) in idx.iter().enumerate() {
            off += i * stride;
            stride *= shape[d];
        }
        out.push(v[off]);
        for d in (0..shape.len()).rev() {
            idx[d] += 1;
            if idx[d] < shape[d] {
                break;
            }
            idx[d] = 0;
        }
    }
    out
}

/// One golden case: its folder and its files.
#[derive(Debug, Clone)]
pub struct Golden {
    /// Case folder.
    pub dir: PathBuf,
}

impl Golden {
    /// The case `name` under `../shared/golden`.
    pub fn case(name: &str) -> Golden {
        Golden {
            dir: crate::shared_dir().join("golden").join(name),
        }
    }

    /// Loads `<file>.npz` of the case.
    pub fn npz(&self, file: &str) -> Npz {
        Npz::load(&self.dir.join(format!("{file}.npz")))
    }
}

/// The golden pyramid of `inputs.npz`, converted to the engine's types (u32 indices).
#[derive(Debug, Clone)]
pub struct GoldenPyramid {
    /// Stacked points per level.
    pub points: Vec<Vec<[f32; 3]>>,
    /// Reference counts per level.
    pub n_ref: Vec<usize>,
    /// `(indices, width, pad)` per table.
    pub neighbors: Vec<(Vec<u32>, usize, u32)>,
    /// Subsampling tables.
    pub subsampling: Vec<(Vec<u32>, usize, u32)>,
    /// Upsampling tables.
    pub upsampling: Vec<(Vec<u32>, usize, u32)>,
}

fn table(a: &Array, pad: usize) -> (Vec<u32>, usize, u32) {
    let idx = a.i64().iter().map(|&i| i as u32).collect();
    (idx, a.shape[1], pad as u32)
}

impl GoldenPyramid {
    /// Reads the pyramid of `inputs.npz` with `num_stages` levels.
    pub fn load(inputs: &Npz, num_stages: usize) -> GoldenPyramid {
        let mut g = GoldenPyramid {
            points: Vec::new(),
            n_ref: Vec::new(),
            neighbors: Vec::new(),
            subsampling: Vec::new(),
            upsampling: Vec::new(),
        };
        for s in 0..num_stages {
            let p = inputs.get(&format!("points_{s}")).f32();
            g.points
                .push(p.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect());
            g.n_ref
                .push(inputs.get(&format!("lengths_{s}")).i64()[0] as usize);
        }
        for s in 0..num_stages {
            let n = g.points[s].len();
            g.neighbors
                .push(table(inputs.get(&format!("neighbors_{s}")), n));
            if s + 1 < num_stages {
                g.subsampling
                    .push(table(inputs.get(&format!("subsampling_{s}")), n));
                let up = g.points[s + 1].len();
                g.upsampling
                    .push(table(inputs.get(&format!("upsampling_{s}")), up));
            }
        }
        g
    }

    /// Borrowed view for the engine.
    pub fn view(&self) -> PyramidView<'_> {
        let mut v = PyramidView::default();
        fn t(x: &(Vec<u32>, usize, u32)) -> Table<'_> {
            Table {
                indices: speal_core::pyramid::Indices::U32(&x.0),
                width: x.1,
                pad: x.2,
            }
        }
        for (p, &n_ref) in self.points.iter().zip(&self.n_ref) {
            v.levels.push(Level { points: p, n_ref }).unwrap();
        }
        for x in &self.neighbors {
            v.neighbors.push(t(x)).unwrap();
        }
        for x in &self.subsampling {
            v.subsampling.push(t(x)).unwrap();
        }
        for x in &self.upsampling {
            v.upsampling.push(t(x)).unwrap();
        }
        v
    }
}

/// Points from a flat `[x, y, z, …]` array.
pub fn points(a: &[f32]) -> Vec<Point> {
    a.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

/// The rows of `points_{level}` split into `[ref, src]` by `lengths_{level}`.
pub fn split_level(inputs: &Npz, level: usize) -> [Vec<Point>; 2] {
    let all = points(inputs.get(&format!("points_{level}")).f32());
    let n_ref = inputs.get(&format!("lengths_{level}")).i64()[0] as usize;
    [all[..n_ref].to_vec(), all[n_ref..].to_vec()]
}

/// The 16 entries of a 4×4 transform, row-major.
pub fn flat(t: &[[f32; 4]; 4]) -> Vec<f32> {
    t.iter().flatten().copied().collect()
}
