//! PyTorch checkpoints (`torch.save`): the zip container of PyTorch ≥ 1.6 (`.pth`, and the
//! release files named `.pth.tar`, which are zip pickles, not tar archives), plus the older
//! legacy-pickle and tar containers, all through burn's `pytorch-reader`.
//!
//! The saved object is either a bare state dict or a trainer checkpoint that nests it, e.g.
//! GeoTransformer's `{'epoch': int, 'iteration': int, 'model': OrderedDict}` (facts §7.1).
//! Nested dictionaries are flattened to dotted keys; 0-d tensors keep the shape `[]`.

use std::collections::BTreeMap;
use std::path::Path;

use pytorch_reader::{DType, PickleValue, PytorchError, PytorchReader};

use super::{ImportError, StateDict, TensorData};

/// Top-level keys under which trainer checkpoints keep the state dict, tried in order.
pub const WRAPPER_KEYS: [&str; 2] = ["model", "state_dict"];

/// Prefix `DistributedDataParallel` puts in front of every key.
const DDP_PREFIX: &str = "module.";

/// Reads every tensor of a PyTorch checkpoint as f32.
///
/// * A root dictionary whose `model` (or else `state_dict`) entry is itself a dictionary is
///   a trainer checkpoint: only that entry is read (optimizer state and counters are
///   ignored). Otherwise the root is the state dict.
/// * Keys are the dotted paths through nested dictionaries; a `module.` prefix on every key
///   (a `DistributedDataParallel` save) is removed.
/// * f32 tensors are copied bit for bit; f64, f16 and bf16 are converted to f32, integer and
///   bool tensors to their f32 values (a model blob never needs them, so strict validation
///   reports them as unexpected rather than this reader refusing the file).
pub fn read_pth(path: &Path) -> Result<StateDict, ImportError> {
    let p = path.display().to_string();
    let fail = |e: PytorchError| match e {
        PytorchError::Io(source) if source.kind() == std::io::ErrorKind::NotFound => {
            ImportError::Io {
                path: p.clone(),
                source,
            }
        }
        e => ImportError::Format {
            path: p.clone(),
            reason: format!("not a readable PyTorch checkpoint: {e}"),
        },
    };
    let root = PytorchReader::read_pickle_data(path, None).map_err(fail)?;
    let wrapper = match &root {
        PickleValue::Dict(d) => WRAPPER_KEYS
            .into_iter()
            .find(|k| matches!(d.get(*k), Some(PickleValue::Dict(_)))),
        _ => None,
    };
    drop(root);
    let reader = match wrapper {
        Some(key) => PytorchReader::with_top_level_key(path, key),
        None => PytorchReader::new(path),
    }
    .map_err(fail)?;
    let tensors = reader.into_tensors();
    if tensors.is_empty() {
        return Err(ImportError::Format {
            path: p,
            reason: match wrapper {
                Some(key) => format!("the checkpoint's '{key}' entry holds no tensors"),
                None => "the checkpoint holds no tensors (not a state dict)".to_owned(),
            },
        });
    }
    let strip = tensors.keys().all(|k| k.starts_with(DDP_PREFIX));
    let mut out = BTreeMap::new();
    for (name, tensor) in tensors {
        let bytes = tensor.read().map_err(|e| ImportError::Format {
            path: p.clone(),
            reason: format!("reading tensor data: {e}"),
        })?;
        let values = to_f32(tensor.dtype(), &bytes);
        let shape = tensor.shape().to_vec();
        if values.len() != shape.iter().product::<usize>() {
            return Err(ImportError::Format {
                path: p,
                reason: format!("tensor {name}: data does not match its shape {shape:?}"),
            });
        }
        let key = match name.strip_prefix(DDP_PREFIX) {
            Some(rest) if strip => rest.to_owned(),
            _ => name,
        };
        out.insert(key, TensorData { shape, values });
    }
    Ok(StateDict { tensors: out })
}

/// Converts the reader's contiguous, native-endian element bytes to f32 values.
fn to_f32(dtype: DType, b: &[u8]) -> Vec<f32> {
    fn each<const N: usize>(b: &[u8], f: impl Fn([u8; N]) -> f32) -> Vec<f32> {
        b.chunks_exact(N)
            .map(|c| {
                let mut a = [0u8; N];
                a.copy_from_slice(c);
                f(a)
            })
            .collect()
    }
    match dtype {
        DType::F32 => each(b, f32::from_ne_bytes),
        DType::F64 => each(b, |a| f64::from_ne_bytes(a) as f32),
        DType::F16 => each(b, |a| half::f16::from_ne_bytes(a).to_f32()),
        DType::BF16 => each(b, |a| half::bf16::from_ne_bytes(a).to_f32()),
        DType::I64 => each(b, |a| i64::from_ne_bytes(a) as f32),
        DType::I32 => each(b, |a| i32::from_ne_bytes(a) as f32),
        DType::I16 => each(b, |a| i16::from_ne_bytes(a) as f32),
        DType::I8 => each(b, |a: [u8; 1]| a[0] as i8 as f32),
        DType::U64 => each(b, |a| u64::from_ne_bytes(a) as f32),
        DType::U32 => each(b, |a| u32::from_ne_bytes(a) as f32),
        DType::U16 => each(b, |a| u16::from_ne_bytes(a) as f32),
        DType::U8 | DType::Bool => each(b, |a: [u8; 1]| a[0] as f32),
    }
}
