//! NumPy `.npy` through `npyz`: reading `float32`/`float64` arrays of shape `N×k`, `k ≥ 3`;
//! writing any array ([`npy_bytes`], [`write_npy`]).

use npyz::{DType, NpyFile, NpyHeader, Order, TypeChar};

use super::{CloudError, CloudFormat, Input, PointSink};

const FORMAT: CloudFormat = CloudFormat::Npy;

/// The bytes of a `.npy` file holding `data` (row-major) with `shape`.
pub fn npy_bytes<T: npyz::AutoSerialize + Copy>(
    shape: &[u64],
    data: &[T],
) -> std::io::Result<Vec<u8>> {
    use npyz::WriterBuilder;
    let mut out = Vec::new();
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(shape)
        .writer(&mut out)
        .begin_nd()?;
    w.extend(data.iter().copied())?;
    w.finish()?;
    Ok(out)
}

/// Writes `data` with `shape` as a `.npy` file at `path`.
pub fn write_npy<T: npyz::AutoSerialize + Copy>(
    path: &std::path::Path,
    shape: &[u64],
    data: &[T],
) -> std::io::Result<()> {
    std::fs::write(path, npy_bytes(shape, data)?)
}

/// Writes an N×3 cloud as a `.npy` file (`f32` or `f64`, as the points are).
pub fn write_points<T: npyz::AutoSerialize + Copy>(
    path: &std::path::Path,
    points: &[[T; 3]],
) -> std::io::Result<()> {
    write_npy(path, &[points.len() as u64, 3], points.as_flattened())
}

pub(crate) fn read(input: Input<'_>) -> Result<PointSink, CloudError> {
    let path = input.path;
    let bytes = input.read_all()?;
    let malformed = |reason: String| CloudError::malformed(path, FORMAT, reason);
    let unsupported = |reason: String| CloudError::unsupported(path, FORMAT, reason);

    check_nesting(&bytes).map_err(malformed)?;
    check_shape_fits(&bytes).map_err(malformed)?;
    let mut data = bytes.as_slice();
    let header = NpyHeader::from_reader(&mut data).map_err(|e| malformed(e.to_string()))?;

    let (rows, cols) = match *header.shape() {
        [rows, cols] if cols >= 3 => (rows, cols),
        [_, cols] => {
            return Err(unsupported(format!(
                "array has {cols} columns, expected at least 3 (x, y, z)"
            )));
        }
        ref shape => {
            return Err(unsupported(format!(
                "array shape {shape:?} is not 2-D (expected N×3 or N×k with k ≥ 3)"
            )));
        }
    };
    let item_bytes = match header.dtype() {
        DType::Plain(ts) if ts.type_char() == TypeChar::Float && ts.size_field() == 4 => 4,
        DType::Plain(ts) if ts.type_char() == TypeChar::Float && ts.size_field() == 8 => 8,
        other => {
            return Err(unsupported(format!(
                "dtype {} is not supported (expected float32 or float64)",
                other.descr()
            )));
        }
    };
    let needed = rows
        .checked_mul(cols)
        .and_then(|n| n.checked_mul(item_bytes));
    if needed.is_none_or(|n| n > data.len() as u64) {
        return Err(malformed(format!(
            "header declares {rows}×{cols} values of {item_bytes} bytes but only {} data bytes follow",
            data.len()
        )));
    }

    let order = header.order();
    let file = NpyFile::with_header(header, data);
    let values: Vec<f64> = if item_bytes == 4 {
        let reader = file.data::<f32>().map_err(|e| unsupported(e.to_string()))?;
        reader
            .map(|v| v.map(f64::from))
            .collect::<Result<_, _>>()
            .map_err(|e| malformed(e.to_string()))?
    } else {
        let reader = file.data::<f64>().map_err(|e| unsupported(e.to_string()))?;
        reader
            .collect::<Result<_, _>>()
            .map_err(|e| malformed(e.to_string()))?
    };

    // Both fit in usize: `values` holds rows × cols elements.
    let rows = usize::try_from(rows).unwrap_or(0);
    let cols = usize::try_from(cols).unwrap_or(0);
    let at = |r: usize, c: usize| -> Option<f64> {
        let index = match order {
            Order::C => r.checked_mul(cols)?.checked_add(c)?,
            Order::Fortran => c.checked_mul(rows)?.checked_add(r)?,
        };
        values.get(index).copied()
    };
    let mut sink = PointSink::with_capacity(rows);
    for r in 0..rows {
        match (at(r, 0), at(r, 1), at(r, 2)) {
            (Some(x), Some(y), Some(z)) => sink.push_f64([x, y, z]),
            _ => return Err(malformed(format!("row {r} is missing values"))),
        }
    }
    Ok(sink)
}

/// Deepest bracket nesting a header may have: a NumPy header is a dict holding a shape tuple
/// (depth 2), or a structured dtype's list of tuples (depth 4).
const MAX_NESTING: usize = 8;

/// Rejects headers nested deeper than [`MAX_NESTING`] before the Python-literal parser (ours
/// and `npyz`'s) sees them: it backtracks exponentially on nested brackets (found by
/// fuzzing: a 118-byte header of `{{{…` ran for minutes).
fn check_nesting(bytes: &[u8]) -> Result<(), String> {
    let Some((text, _)) = header_text(bytes) else {
        return Ok(());
    };
    let (mut depth, mut deepest, mut quote) = (0usize, 0usize, None);
    for &b in text {
        match (quote, b) {
            (Some(q), _) if b == q => quote = None,
            (Some(_), _) => {}
            (None, b'\'' | b'"') => quote = Some(b),
            (None, b'{' | b'[' | b'(') => {
                depth += 1;
                deepest = deepest.max(depth);
            }
            (None, b'}' | b']' | b')') => depth = depth.saturating_sub(1),
            _ => {}
        }
    }
    if deepest > MAX_NESTING {
        return Err(format!(
            "header nests brackets {deepest} deep (a NumPy header nests at most {MAX_NESTING})"
        ));
    }
    Ok(())
}

/// Rejects headers whose shape multiplies past `u64` (which `npyz` does not check).
///
/// Only that one condition is decided here; any other header problem is left to `npyz`,
/// which reports it in its own words.
fn check_shape_fits(bytes: &[u8]) -> Result<(), String> {
    use py_literal::Value;

    let Some(entries) = header_dict(bytes) else {
        return Ok(());
    };
    for (key, value) in &entries {
        if key.as_string().is_none_or(|k| k != "shape") {
            continue;
        }
        let (Value::Tuple(dims) | Value::List(dims)) = value else {
            continue;
        };
        let dims: Option<Vec<u64>> = dims
            .iter()
            .map(|d| match d {
                Value::Integer(i) => u64::try_from(i).ok(),
                _ => None,
            })
            .collect();
        let Some(dims) = dims else {
            continue;
        };
        let fits = dims
            .iter()
            .filter(|&&d| d != 0)
            .try_fold(1u64, |acc, &d| acc.checked_mul(d))
            .is_some();
        if !fits {
            return Err(format!("array shape {dims:?} is too large"));
        }
    }
    Ok(())
}

/// The header text of an `.npy` file: as many bytes as it declares or what there is, and
/// whether that is all it declares.
fn header_text(bytes: &[u8]) -> Option<(&[u8], bool)> {
    let rest = bytes.strip_prefix(b"\x93NUMPY")?;
    let (&major, rest) = rest.split_first()?;
    let (_minor, rest) = rest.split_first()?;
    let (len, rest) = if major == 1 {
        let (len, rest) = rest.split_first_chunk::<2>()?;
        (usize::from(u16::from_le_bytes(*len)), rest)
    } else {
        let (len, rest) = rest.split_first_chunk::<4>()?;
        (usize::try_from(u32::from_le_bytes(*len)).ok()?, rest)
    };
    Some((&rest[..len.min(rest.len())], len <= rest.len()))
}

/// The entries of an `.npy` header dictionary, if the header is complete and parses.
fn header_dict(bytes: &[u8]) -> Option<Vec<(py_literal::Value, py_literal::Value)>> {
    let (text, complete) = header_text(bytes)?;
    if !complete {
        return None;
    }
    let text = std::str::from_utf8(text).ok()?;
    match text.trim_end().parse::<py_literal::Value>().ok()? {
        py_literal::Value::Dict(entries) => Some(entries),
        _ => None,
    }
}
