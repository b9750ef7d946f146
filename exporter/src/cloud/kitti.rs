//! KITTI velodyne scans: raw little-endian `f32` records `x, y, z, reflectance`.

use super::{CloudError, CloudFormat, Input, PointSink};

/// Bytes per record: four little-endian `f32`.
const RECORD: usize = 16;

pub(crate) fn read(input: Input<'_>) -> Result<PointSink, CloudError> {
    let path = input.path;
    let bytes = input.read_all()?;
    let (records, rest) = bytes.as_chunks::<RECORD>();
    if !rest.is_empty() {
        return Err(CloudError::malformed(
            path,
            CloudFormat::KittiBin,
            format!(
                "length {} bytes is not a multiple of {RECORD} (x, y, z, reflectance as f32)",
                bytes.len()
            ),
        ));
    }
    let mut sink = PointSink::with_capacity(records.len());
    for record in records {
        let (fields, _) = record.as_chunks::<4>();
        if let [x, y, z, _reflectance] = fields {
            sink.push([
                f32::from_le_bytes(*x),
                f32::from_le_bytes(*y),
                f32::from_le_bytes(*z),
            ]);
        }
    }
    Ok(sink)
}
