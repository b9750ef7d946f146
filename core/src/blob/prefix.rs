//! The fixed 32-byte blob prefix and the blob CRC, shared by the reader and the exporter's writer.

use crc::{CRC_32_ISO_HDLC, Crc};

use crate::error::{Error, Result};

/// First eight bytes of every blob (PNG-style: a high byte, the name, CR LF).
pub const MAGIC: [u8; 8] = *b"\x89SPEAL\r\n";
/// The format version this engine reads and the exporter writes.
pub const FORMAT_VERSION: u32 = 1;
/// Length of the fixed prefix; the postcard header follows it.
pub const PREFIX_LEN: usize = 32;
/// Alignment of the payload offset (relative to the blob start).
pub const PAYLOAD_ALIGN: usize = 64;
/// Alignment of every tensor offset inside the payload, as the exporter writes it.
pub const TENSOR_ALIGN: usize = 64;
/// Alignment the blob's first byte must have in memory for in-place f32 views.
pub const REQUIRED_ALIGN: usize = 4;

const CRC32: Crc<u32> = Crc::<u32>::new(&CRC_32_ISO_HDLC);
const CRC_FIELD: core::ops::Range<usize> = 24..28;

/// `x` rounded up to a multiple of `align` (a power of two); `None` on overflow.
pub const fn align_up(x: u64, align: u64) -> Option<u64> {
    match x.checked_add(align - 1) {
        Some(v) => Some(v & !(align - 1)),
        None => None,
    }
}

/// CRC-32 (ISO-HDLC, as zlib) over `blob`, the whole blob up to its announced length, with the
/// CRC field itself read as zero. Bytes a short slice lacks are left out, so any slice has a
/// CRC (the reader refuses a blob shorter than its prefix before it asks).
pub fn blob_crc(blob: &[u8]) -> u32 {
    let n = blob.len();
    let mut d = CRC32.digest();
    d.update(&blob[..n.min(CRC_FIELD.start)]);
    d.update(&[0; 4][..n.clamp(CRC_FIELD.start, CRC_FIELD.end) - CRC_FIELD.start]);
    d.update(blob.get(CRC_FIELD.end..).unwrap_or(&[]));
    d.finalize()
}

/// The decoded fixed prefix.
///
/// | offset | type | field |
/// |---|---|---|
/// | 0 | `[u8; 8]` | [`MAGIC`] |
/// | 8 | u32 LE | format version |
/// | 12 | u32 LE | header length H |
/// | 16 | u64 LE | payload length P |
/// | 24 | u32 LE | CRC-32 |
/// | 28 | u32 LE | reserved, 0 |
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Prefix {
    /// Format version.
    pub version: u32,
    /// Length of the postcard header in bytes.
    pub header_len: u32,
    /// Length of the payload in bytes.
    pub payload_len: u64,
    /// Stored CRC-32.
    pub crc: u32,
    /// Reserved, 0 in v1.
    pub reserved: u32,
}

impl Prefix {
    /// Payload offset: the end of the header rounded up to [`PAYLOAD_ALIGN`].
    pub const fn payload_offset(&self) -> u64 {
        // Cannot overflow: header_len < 2^32.
        (PREFIX_LEN as u64 + self.header_len as u64).div_ceil(PAYLOAD_ALIGN as u64)
            * PAYLOAD_ALIGN as u64
    }

    /// Total blob length (payload end), or [`Error::Truncated`] when it overflows u64.
    pub fn total_len(&self) -> Result<u64> {
        self.payload_offset()
            .checked_add(self.payload_len)
            .ok_or(Error::Truncated {
                needed: u64::MAX,
                available: 0,
            })
    }

    /// Decodes and checks magic, version and length of the prefix.
    pub fn decode(bytes: &[u8]) -> Result<Prefix> {
        let head = &bytes[..bytes.len().min(MAGIC.len())];
        if head != &MAGIC[..head.len()] {
            return Err(Error::BadMagic);
        }
        let truncated = |needed: usize| Error::Truncated {
            needed: needed as u64,
            available: bytes.len() as u64,
        };
        if bytes.len() < 12 {
            return Err(truncated(PREFIX_LEN));
        }
        let u32_at =
            |o: usize| u32::from_le_bytes([bytes[o], bytes[o + 1], bytes[o + 2], bytes[o + 3]]);
        let version = u32_at(8);
        if version != FORMAT_VERSION {
            return Err(Error::UnsupportedVersion { found: version });
        }
        if bytes.len() < PREFIX_LEN {
            return Err(truncated(PREFIX_LEN));
        }
        let mut p = [0u8; 8];
        p.copy_from_slice(&bytes[16..24]);
        Ok(Prefix {
            version,
            header_len: u32_at(12),
            payload_len: u64::from_le_bytes(p),
            crc: u32_at(24),
            reserved: u32_at(28),
        })
    }

    /// Encodes the prefix (the writer fills `crc` after computing [`blob_crc`]).
    pub fn encode(&self) -> [u8; PREFIX_LEN] {
        let mut out = [0u8; PREFIX_LEN];
        out[..8].copy_from_slice(&MAGIC);
        out[8..12].copy_from_slice(&self.version.to_le_bytes());
        out[12..16].copy_from_slice(&self.header_len.to_le_bytes());
        out[16..24].copy_from_slice(&self.payload_len.to_le_bytes());
        out[24..28].copy_from_slice(&self.crc.to_le_bytes());
        out[28..32].copy_from_slice(&self.reserved.to_le_bytes());
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Slices shorter than the CRC field hash the bytes they have (with the field's bytes
    /// read as zero); none panics.
    #[test]
    fn crc_of_short_slices() {
        let bytes: [u8; 40] = core::array::from_fn(|i| i as u8 + 1);
        for n in 0..=bytes.len() {
            let mut zeroed = bytes;
            zeroed[24..28].fill(0);
            let expected = CRC32.checksum(&zeroed[..n]);
            assert_eq!(blob_crc(&bytes[..n]), expected, "{n} bytes");
        }
    }
}
