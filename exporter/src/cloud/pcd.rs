//! PCD reading through `pcd-rs`: fields `x`, `y`, `z` of type `F` (size 4 or 8).
//!
//! The header is checked here first (record size, data length, compressed sizes) so that
//! a file whose header disagrees with its data is an error rather than a huge allocation.

use std::io::Cursor;

use pcd_rs::{DataKind, DynReader, Field, PcdMeta, ValueKind};

use super::{CloudError, CloudFormat, Input, PointSink};

const FORMAT: CloudFormat = CloudFormat::Pcd;

/// Largest accepted record (one point with all its fields), in bytes.
const MAX_RECORD_BYTES: usize = 1 << 20;

/// LZF expands at most 88× (a 3-byte back reference yields 264 bytes); allow some slack.
const MAX_LZF_RATIO: u64 = 128;

pub(crate) fn read(input: Input<'_>) -> Result<PointSink, CloudError> {
    let path = input.path;
    let bytes = input.read_all()?;
    let malformed = |reason: String| CloudError::malformed(path, FORMAT, reason);

    let mut cursor = Cursor::new(bytes.as_slice());
    let meta = PcdMeta::from_reader(&mut cursor).map_err(|e| malformed(e.to_string()))?;
    let data = usize::try_from(cursor.position())
        .ok()
        .and_then(|start| bytes.get(start..))
        .unwrap_or_default();

    let layout = Layout::new(&meta).map_err(|e| e.into_error(path))?;
    check_data_size(&meta, layout.record_bytes, data).map_err(malformed)?;

    let reader = DynReader::from_bytes(&bytes).map_err(|e| malformed(e.to_string()))?;
    let mut sink = PointSink::with_capacity(usize::try_from(meta.num_points).unwrap_or(0));
    for (index, record) in reader.enumerate() {
        let record = record.map_err(|e| malformed(format!("point {index}: {e}")))?;
        let mut xyz = [0.0f64; 3];
        for (value, &field) in xyz.iter_mut().zip(&layout.xyz) {
            *value = match record.0.get(field) {
                Some(Field::F32(v)) => v.first().map(|&v| f64::from(v)),
                Some(Field::F64(v)) => v.first().copied(),
                _ => None,
            }
            .ok_or_else(|| malformed(format!("point {index}: missing coordinate")))?;
        }
        sink.push_f64(xyz);
    }
    Ok(sink)
}

/// Where the coordinates sit in a record, and the record's size.
struct Layout {
    /// Index of `x`, `y`, `z` among the non-padding fields (as `DynRecord` holds them).
    xyz: [usize; 3],
    record_bytes: usize,
}

enum LayoutError {
    Malformed(String),
    Unsupported(String),
}

impl LayoutError {
    fn into_error(self, path: &std::path::Path) -> CloudError {
        match self {
            LayoutError::Malformed(r) => CloudError::malformed(path, FORMAT, r),
            LayoutError::Unsupported(r) => CloudError::unsupported(path, FORMAT, r),
        }
    }
}

impl Layout {
    fn new(meta: &PcdMeta) -> Result<Layout, LayoutError> {
        let too_large = || LayoutError::Malformed("point record is too large".to_owned());
        let mut record_bytes = 0usize;
        let mut xyz = [None; 3];
        let mut value_index = 0usize;
        for def in meta.field_defs.iter() {
            let count = usize::try_from(def.count).map_err(|_| too_large())?;
            let bytes = def
                .kind
                .byte_size()
                .checked_mul(count)
                .ok_or_else(too_large)?;
            record_bytes = record_bytes
                .checked_add(bytes)
                .filter(|&n| n <= MAX_RECORD_BYTES)
                .ok_or_else(too_large)?;
            if def.is_padding() {
                continue;
            }
            let slot = match def.name.as_str() {
                "x" => Some(&mut xyz[0]),
                "y" => Some(&mut xyz[1]),
                "z" => Some(&mut xyz[2]),
                _ => None,
            };
            if let Some(slot) = slot {
                if !matches!(def.kind, ValueKind::F32 | ValueKind::F64) {
                    return Err(LayoutError::Unsupported(format!(
                        "field `{}` has type {:?}, expected F4 or F8",
                        def.name, def.kind
                    )));
                }
                if def.count != 1 {
                    return Err(LayoutError::Unsupported(format!(
                        "field `{}` has COUNT {}, expected 1",
                        def.name, def.count
                    )));
                }
                *slot = Some(value_index);
            }
            value_index += 1;
        }
        match xyz {
            [Some(x), Some(y), Some(z)] => Ok(Layout {
                xyz: [x, y, z],
                record_bytes,
            }),
            _ => Err(LayoutError::Malformed(
                "FIELDS must include x, y and z".to_owned(),
            )),
        }
    }
}

/// Checks that the data section can hold the points the header declares.
fn check_data_size(meta: &PcdMeta, record_bytes: usize, data: &[u8]) -> Result<(), String> {
    let points = meta.num_points;
    let needed = u64::try_from(record_bytes)
        .ok()
        .and_then(|r| r.checked_mul(points));
    let available = data.len() as u64;
    match meta.data {
        DataKind::Ascii => Ok(()),
        DataKind::Binary => match needed {
            Some(n) if n <= available => Ok(()),
            _ => Err(format!(
                "header declares {points} points of {record_bytes} bytes but the binary data has only {available} bytes"
            )),
        },
        DataKind::BinaryCompressed => {
            let (Some(compressed), Some(uncompressed)) = (le_u32(data, 0), le_u32(data, 4)) else {
                return Err("binary_compressed data is missing its size fields".to_owned());
            };
            let (compressed, uncompressed) = (u64::from(compressed), u64::from(uncompressed));
            if compressed == 0 && uncompressed == 0 {
                return Ok(());
            }
            if compressed > available.saturating_sub(8) {
                return Err(format!(
                    "binary_compressed data declares {compressed} compressed bytes but only {} follow",
                    available.saturating_sub(8)
                ));
            }
            if needed != Some(uncompressed) {
                return Err(format!(
                    "binary_compressed data declares {uncompressed} uncompressed bytes but {points} points of {record_bytes} bytes are expected"
                ));
            }
            if uncompressed > compressed.saturating_mul(MAX_LZF_RATIO) {
                return Err(format!(
                    "binary_compressed data declares {uncompressed} uncompressed bytes from only {compressed} compressed bytes"
                ));
            }
            Ok(())
        }
    }
}

fn le_u32(data: &[u8], at: usize) -> Option<u32> {
    let bytes = data.get(at..at.checked_add(4)?)?;
    Some(u32::from_le_bytes(bytes.try_into().ok()?))
}
