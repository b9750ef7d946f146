//! LAS and LAZ reading through the `las` crate (LAZ via its `laz` feature).
//!
//! Before a LAZ file reaches the decompressor, its LASzip description and chunk table
//! header are checked here: the decompressor trusts them and would otherwise panic or
//! attempt huge allocations on a damaged file. The same holds for the first extended VLR of
//! LAS 1.4, whose 64-bit length the `las` crate allocates before reading: it must fit in the
//! file.

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};

use las::{Header, PointDataBuilder, Reader};

use super::{CloudError, CloudFormat, Input, PointSink};

const FORMAT: CloudFormat = CloudFormat::Las;

/// Points decoded per batch at most, so a header's point count never sizes an allocation.
const BATCH: u64 = 1 << 16;
/// Bytes of raw records per batch at most: the `las` crate sizes its read buffer as points ×
/// record length, and a damaged header may declare 64 KiB records (found by fuzzing: a
/// 376-byte file made it allocate 2.6 GB).
const BATCH_BYTES: u64 = 16 << 20;

pub(crate) fn read(input: Input<'_>) -> Result<PointSink, CloudError> {
    let path = input.path;
    let malformed = |e: las::Error| CloudError::malformed(path, FORMAT, e.to_string());
    let mut file = BufReader::new(input.file);
    check_evlr(&mut file, input.len)
        .map_err(|reason| CloudError::malformed(path, FORMAT, reason))?;
    file.seek(SeekFrom::Start(0))
        .map_err(|e| CloudError::io(path, e))?;
    let header = Header::new(&mut file).map_err(malformed)?;
    if header.point_format().is_compressed {
        let data_start = file
            .stream_position()
            .map_err(|e| CloudError::io(path, e))?;
        check_laz(&header, &mut file, data_start, input.len)
            .map_err(|reason| CloudError::malformed(path, FORMAT, reason))?;
    }
    file.seek(SeekFrom::Start(0))
        .map_err(|e| CloudError::io(path, e))?;

    let mut reader = Reader::new(file).map_err(malformed)?;
    let declared = reader.header().number_of_points();
    let mut sink = PointSink::with_capacity(usize::try_from(declared).unwrap_or(0));
    let mut batch = PointDataBuilder::new().for_header(reader.header()).build();
    let record = u64::from(reader.header().point_format().len()).max(1);
    let per_batch = (BATCH_BYTES / record).clamp(1, BATCH);
    // A damaged LAZ stream can trip the decoder's own assertions (an arithmetic-coder symbol
    // out of range, a debug assertion of the `laz` crate, found by fuzzing): that panic is
    // this file's error, not the process's. Release builds do not assert there.
    let decoded = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        loop {
            let n = reader.fill_points(per_batch, &mut batch)?;
            if n == 0 {
                return Ok(());
            }
            // `x()`, `y()`, `z()` apply the header's scale and offset in f64.
            for ((x, y), z) in batch.x().zip(batch.y()).zip(batch.z()) {
                sink.push_f64([x, y, z]);
            }
        }
    }));
    match decoded {
        Ok(result) => result.map_err(malformed)?,
        Err(_) => {
            return Err(CloudError::malformed(
                path,
                FORMAT,
                "the compressed point stream is damaged (the LAZ decoder failed)".to_string(),
            ));
        }
    }
    Ok(sink)
}

/// Bytes of an extended VLR's header: reserved u16, user id [u8; 16], record id u16, record
/// length u64, description [u8; 32].
const EVLR_HEADER: u64 = 60;

/// Checks what the `las` crate computes from the raw header without checking: the end of the
/// point records (offset + count × record length, which overflowed in its arithmetic on a
/// fuzzed header) and the first extended VLR (LAS 1.4), header and record, inside the file.
fn check_evlr(file: &mut BufReader<File>, file_len: u64) -> Result<(), String> {
    let raw = las::raw::Header::read_from(&mut *file).map_err(|e| e.to_string())?;
    // The point count as the crate takes it: the legacy field, else the 64-bit one.
    let legacy = u64::from(raw.number_of_point_records);
    let count = match raw.large_file {
        Some(lf) if legacy == 0 => lf.number_of_point_records,
        _ => legacy,
    };
    let record = u64::from(raw.point_data_record_length);
    if count
        .checked_mul(record)
        .and_then(|b| b.checked_add(u64::from(raw.offset_to_point_data)))
        .is_none()
    {
        return Err(format!(
            "the header declares {count} points of {record} bytes, more than any file holds"
        ));
    }
    let Some(evlr) = raw.evlr else {
        return Ok(());
    };
    let start = evlr.start_of_first_evlr;
    if evlr.number_of_evlrs == 0 {
        return Ok(());
    }
    let past = || {
        format!("the extended VLR at byte {start} lies past the end of the {file_len}-byte file")
    };
    if start
        .checked_add(EVLR_HEADER)
        .is_none_or(|end| end > file_len)
    {
        return Err(past());
    }
    file.seek(SeekFrom::Start(start + 20))
        .map_err(|e| e.to_string())?;
    let mut len = [0u8; 8];
    file.read_exact(&mut len).map_err(|e| e.to_string())?;
    let len = u64::from_le_bytes(len);
    if (start + EVLR_HEADER)
        .checked_add(len)
        .is_none_or(|end| end > file_len)
    {
        return Err(format!(
            "the extended VLR at byte {start} declares {len} bytes in a {file_len}-byte file"
        ));
    }
    Ok(())
}

/// Checks what the LAZ decompressor takes on trust: a non-empty item list whose sizes add
/// up to the point record, and a chunk count the file could hold.
fn check_laz(
    header: &Header,
    file: &mut BufReader<File>,
    data_start: u64,
    file_len: u64,
) -> Result<(), String> {
    let vlr = header.laz_vlr().map_err(|e| e.to_string())?;
    let items = vlr.items();
    let item_bytes: u64 = items.iter().map(|item| u64::from(item.size())).sum();
    let record_bytes = u64::from(header.point_format().len());
    if items.is_empty() || item_bytes != record_bytes {
        return Err(format!(
            "LASzip items describe {item_bytes}-byte points but the point format has {record_bytes}-byte records"
        ));
    }
    // Compressor types 2 (point-wise chunked) and 3 (layered chunked) have a chunk table.
    let compressor = header
        .vlrs()
        .iter()
        .find(|v| v.user_id == "laszip encoded" && v.record_id == 22204)
        .and_then(|v| v.data.first_chunk::<2>())
        .map(|b| u16::from_le_bytes(*b));
    if !matches!(compressor, Some(2 | 3)) {
        return Ok(());
    }
    let Some(chunks) = chunk_count(file, data_start) else {
        return Ok(());
    };
    if chunks > file_len {
        return Err(format!(
            "LAZ chunk table declares {chunks} chunks in a {file_len}-byte file"
        ));
    }
    // Variable-size chunks: the decompressor takes each chunk's point count from the table
    // and indexes past its end when the header declares more points than the table holds
    // (found by fuzzing).
    if vlr.uses_variable_size_chunks() {
        file.seek(SeekFrom::Start(data_start))
            .map_err(|e| e.to_string())?;
        let Ok(table) = laz::laszip::ChunkTable::read_from(&mut *file, &vlr) else {
            return Ok(());
        };
        let covered = table
            .as_ref()
            .iter()
            .fold(0u64, |sum, entry| sum.saturating_add(entry.point_count));
        let declared = header.number_of_points();
        if covered < declared {
            return Err(format!(
                "the header declares {declared} points but the LAZ chunk table holds {covered}"
            ));
        }
    }
    Ok(())
}

/// The chunk count from the LAZ chunk table header, located as the decompressor does:
/// through the offset at the start of the point data, or the copy in the last 8 bytes.
/// `None` where there is no readable table (the decompressor then reports the problem).
fn chunk_count(file: &mut BufReader<File>, data_start: u64) -> Option<u64> {
    let start = i64::try_from(data_start).ok()?;
    file.seek(SeekFrom::Start(data_start)).ok()?;
    let mut offset = read_i64(file)?;
    if offset <= start {
        file.seek(SeekFrom::End(-8)).ok()?;
        offset = read_i64(file)?;
        if offset <= start {
            return None;
        }
    }
    file.seek(SeekFrom::Start(u64::try_from(offset).ok()?))
        .ok()?;
    let mut table = [0u8; 8];
    file.read_exact(&mut table).ok()?;
    let (_version, count) = table.split_at(4);
    Some(u64::from(u32::from_le_bytes(count.try_into().ok()?)))
}

fn read_i64(file: &mut BufReader<File>) -> Option<i64> {
    let mut bytes = [0u8; 8];
    file.read_exact(&mut bytes).ok()?;
    Some(i64::from_le_bytes(bytes))
}
