//! Weight blob format v1 (see `core/BLOB_FORMAT.md`): parse and verify a blob from `&[u8]`
//! without copying any tensor.
//!
//! [`Blob::parse`] checks, in this order: magic, version, prefix length, alignment of the blob
//! start, announced length, CRC-32, header decoding, configuration ranges and every tensor-table
//! entry. The checks after the CRC only fail for blobs a foreign writer produced, but still
//! return typed errors.

mod prefix;

pub use prefix::{
    FORMAT_VERSION, MAGIC, PAYLOAD_ALIGN, PREFIX_LEN, Prefix, REQUIRED_ALIGN, TENSOR_ALIGN,
    align_up, blob_crc,
};

use serde::{Deserialize, Serialize};

use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::tensor::{DType, Shape, TensorData, TensorView};

/// Embeds a blob file in the firmware image at a 64-byte aligned address, as
/// `&'static [u8]` (plain `include_bytes!` gives alignment 1, and [`Blob::parse`] answers a
/// misaligned start with [`Error::Misaligned`]).
///
/// ```ignore
/// static MODEL: &[u8] = speal_core::include_blob!("../models/speal-kitti.speal");
/// let model = speal_core::Model::open(MODEL)?;
/// ```
#[macro_export]
macro_rules! include_blob {
    ($path:expr) => {{
        #[repr(C, align(64))]
        struct Aligned<T: ?Sized>(T);
        static ALIGNED: &Aligned<[u8]> = &Aligned(*include_bytes!($path));
        &ALIGNED.0
    }};
}

/// One tensor-table entry: name, dtype, shape and byte offset into the payload.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TensorEntry<'a> {
    /// PyTorch state-dict key, e.g. `backbone.encoder1_1.KPConv.weights`.
    #[serde(borrow)]
    pub name: &'a str,
    /// Element type.
    pub dtype: DType,
    /// Shape.
    pub shape: Shape,
    /// Byte offset of the first element, relative to the payload start.
    pub offset: u64,
}

impl TensorEntry<'_> {
    /// Bytes the entry's elements occupy, `None` on overflow.
    pub fn byte_len(&self) -> Option<u64> {
        let n = self.shape.numel()? as u64;
        n.checked_mul(self.dtype.size() as u64)
    }
}

/// A verified blob: configuration, tensor table and payload, all borrowed.
#[derive(Debug, Clone, Copy)]
pub struct Blob<'a> {
    config: ModelConfig,
    table: &'a [u8],
    tensor_count: u32,
    payload: &'a [u8],
}

impl<'a> Blob<'a> {
    /// Verifies `bytes` as a v1 blob. Bytes after the announced length are ignored (flash padding).
    pub fn parse(bytes: &'a [u8]) -> Result<Blob<'a>> {
        let prefix = Prefix::decode(bytes)?;
        if !(bytes.as_ptr() as usize).is_multiple_of(REQUIRED_ALIGN) {
            return Err(Error::Misaligned {
                required: REQUIRED_ALIGN as u32,
            });
        }
        let total = prefix.total_len()?;
        if (bytes.len() as u64) < total {
            return Err(Error::Truncated {
                needed: total,
                available: bytes.len() as u64,
            });
        }
        // `total` fits in `bytes.len()`, so every offset below fits in usize.
        let blob = &bytes[..total as usize];
        let computed = blob_crc(blob);
        if computed != prefix.crc {
            return Err(Error::CrcMismatch {
                stored: prefix.crc,
                computed,
            });
        }
        if prefix.reserved != 0 {
            return Err(Error::MalformedHeader);
        }
        let header = &blob[PREFIX_LEN..PREFIX_LEN + prefix.header_len as usize];
        let payload = &blob[prefix.payload_offset() as usize..];

        let (config, rest) =
            postcard::take_from_bytes::<ModelConfig>(header).map_err(|_| Error::MalformedHeader)?;
        config.validate()?;
        let (tensor_count, table) =
            postcard::take_from_bytes::<u32>(rest).map_err(|_| Error::MalformedHeader)?;
        let blob = Blob {
            config,
            table,
            tensor_count,
            payload,
        };
        blob.check_table()?;
        Ok(blob)
    }

    /// The model configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// Number of tensor-table entries.
    pub fn tensor_count(&self) -> u32 {
        self.tensor_count
    }

    /// Iterates over the tensor table. Entries were verified by [`Blob::parse`].
    pub fn entries(&self) -> Entries<'a> {
        Entries {
            rest: self.table,
            left: self.tensor_count,
        }
    }

    /// Finds an entry by name: its position and contents.
    pub fn find(&self, name: &str) -> Option<(u32, TensorEntry<'a>)> {
        self.entries()
            .enumerate()
            .find(|(_, e)| e.name == name)
            .map(|(i, e)| (i as u32, e))
    }

    /// The in-place view of an entry's elements.
    pub fn view(&self, entry: &TensorEntry<'a>) -> Option<TensorView<'a>> {
        let start = usize::try_from(entry.offset).ok()?;
        let len = usize::try_from(entry.byte_len()?).ok()?;
        let bytes = self.payload.get(start..start.checked_add(len)?)?;
        let data = match entry.dtype {
            DType::F32 => TensorData::F32(bytemuck::try_cast_slice(bytes).ok()?),
            DType::F16 => TensorData::F16(bytemuck::try_cast_slice(bytes).ok()?),
        };
        Some(TensorView {
            shape: entry.shape,
            data,
        })
    }

    /// Every entry decodes, has a valid shape, lies aligned inside the payload, and has a unique name.
    fn check_table(&self) -> Result<()> {
        let mut rest = self.table;
        for i in 0..self.tensor_count {
            let bad = Error::BadTensorTable { entry: i };
            let (entry, r) = postcard::take_from_bytes::<TensorEntry<'a>>(rest).map_err(|_| bad)?;
            rest = r;
            if !entry.shape.is_valid() || entry.offset % entry.dtype.size() as u64 != 0 {
                return Err(bad);
            }
            if self.view(&entry).is_none() {
                return Err(bad);
            }
            if self
                .entries()
                .take(i as usize)
                .any(|e| e.name == entry.name)
            {
                return Err(bad);
            }
        }
        if !rest.is_empty() {
            return Err(Error::MalformedHeader);
        }
        Ok(())
    }
}

/// Iterator over a verified tensor table.
#[derive(Debug, Clone)]
pub struct Entries<'a> {
    rest: &'a [u8],
    left: u32,
}

impl<'a> Iterator for Entries<'a> {
    type Item = TensorEntry<'a>;

    fn next(&mut self) -> Option<TensorEntry<'a>> {
        if self.left == 0 {
            return None;
        }
        let (entry, rest) = postcard::take_from_bytes::<TensorEntry<'a>>(self.rest).ok()?;
        self.rest = rest;
        self.left -= 1;
        Some(entry)
    }
}
