//! Blob format v1: round trip of random configurations and every corruption class.

use half::f16;
use proptest::prelude::*;
use speal_core::Error;
use speal_core::blob::{Blob, FORMAT_VERSION, MAGIC, Prefix, blob_crc};
use speal_core::model::Model;
use speal_core::model::schema::{self, Scope};
use speal_core::tensor::{DType, Shape};
use speal_exporter::blob::{AlignedBytes, BlobWriter, SplitMix64, random_blob};
use speal_host_tests::arb_config;

fn small_blob() -> Vec<u8> {
    let c = speal_core::Preset::GeoTransformer3DMatchSmall.config();
    random_blob(&c, DType::F32, 7).unwrap()
}

fn open(bytes: &[u8]) -> Result<(), Error> {
    let a = AlignedBytes::copy_from(bytes);
    Model::open(a.as_slice()).map(|_| ())
}

/// Re-seals a blob after a deliberate edit (a foreign writer that computes a valid CRC).
fn reseal(bytes: &mut [u8]) {
    let header_len = u32::from_le_bytes(bytes[12..16].try_into().unwrap());
    let payload_len = u64::from_le_bytes(bytes[16..24].try_into().unwrap());
    let p = Prefix {
        version: 1,
        header_len,
        payload_len,
        crc: 0,
        reserved: 0,
    };
    let total = p.total_len().unwrap() as usize;
    let crc = blob_crc(&bytes[..total]);
    bytes[24..28].copy_from_slice(&crc.to_le_bytes());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Every tensor of a random configuration reads back bit-identically (f16: the exact
    /// round-to-nearest half of the written value).
    #[test]
    fn round_trip(config in arb_config(), f16_store in any::<bool>(), seed in any::<u64>()) {
        let dtype = if f16_store { DType::F16 } else { DType::F32 };
        let mut rng = SplitMix64(seed);
        let mut written = Vec::new();
        let mut w = BlobWriter::new(config).unwrap();
        schema::for_each_tensor(&config, |k, s| written.push((k.to_string(), s))).unwrap();
        let mut values = Vec::new();
        for (name, shape) in &written {
            let v: Vec<f32> = (0..shape.numel().unwrap()).map(|_| rng.next_f32() * 100.0).collect();
            w.push(name, *shape, dtype, &v).unwrap();
            values.push(v);
        }
        let bytes = AlignedBytes::copy_from(&w.finish().unwrap());
        let model = Model::open(bytes.as_slice()).unwrap();
        prop_assert_eq!(model.config(), &config);
        prop_assert_eq!(model.tensor_count() as usize, written.len());
        let blob = Blob::parse(bytes.as_slice()).unwrap();
        for ((name, shape), v) in written.iter().zip(&values) {
            let (_, e) = blob.find(name).unwrap();
            prop_assert_eq!(e.shape, *shape);
            let view = blob.view(&e).unwrap();
            prop_assert_eq!(view.dtype(), dtype);
            for (i, &x) in v.iter().enumerate() {
                let got = view.get(i).unwrap();
                let want = match dtype {
                    DType::F32 => x,
                    DType::F16 => f16::from_f32(x).to_f32(),
                };
                prop_assert_eq!(got.to_bits(), want.to_bits());
                if dtype == DType::F16 {
                    prop_assert!((got - x).abs() <= x.abs() * (1.0 / 2048.0) + 1e-7);
                }
            }
            if dtype == DType::F32 {
                prop_assert_eq!(view.as_f32().unwrap(), &v[..]);
            }
        }
    }

    /// Truncation at any offset is `Truncated`.
    #[test]
    fn truncation_anywhere(cut in any::<prop::sample::Index>()) {
        let b = small_blob();
        let at = cut.index(b.len());
        let r = open(&b[..at]);
        let ok = matches!(r, Err(Error::Truncated { .. }));
        prop_assert!(ok, "cut at {}: {:?}", at, r);
    }

    /// One flipped bit anywhere is detected, by the check that owns that byte.
    #[test]
    fn bit_flip_anywhere(pos in any::<prop::sample::Index>(), bit in 0u8..8) {
        let mut b = small_blob();
        let at = pos.index(b.len());
        b[at] ^= 1 << bit;
        let r = open(&b);
        let ok = match at {
            0..8 => r == Err(Error::BadMagic),
            8..12 => matches!(r, Err(Error::UnsupportedVersion { .. })),
            // Lengths: a longer announced blob is truncated; any other change fails the CRC.
            12..24 => matches!(r, Err(Error::Truncated { .. }) | Err(Error::CrcMismatch { .. })),
            _ => matches!(r, Err(Error::CrcMismatch { .. })),
        };
        prop_assert!(ok, "flip at {} bit {}: {:?}", at, bit, r);
    }

    /// A blob whose start is not 4-byte aligned is `Misaligned`.
    #[test]
    fn misaligned_start(shift in 1usize..4) {
        let b = small_blob();
        let mut buf = AlignedBytes::copy_from(&vec![0u8; b.len() + 4]);
        buf.as_mut_slice()[shift..shift + b.len()].copy_from_slice(&b);
        let r = Model::open(&buf.as_slice()[shift..shift + b.len()]).map(|_| ());
        prop_assert_eq!(r, Err(Error::Misaligned { required: 4 }));
    }
}

#[test]
fn wrong_magic_and_version() {
    let mut b = small_blob();
    b[..8].copy_from_slice(b"\x89PNG\r\n\x1a\n");
    assert_eq!(open(&b), Err(Error::BadMagic));
    assert_eq!(open(b"hello"), Err(Error::BadMagic));
    assert_eq!(
        open(&[]),
        Err(Error::Truncated {
            needed: 32,
            available: 0
        })
    );
    let mut b = small_blob();
    b[8..12].copy_from_slice(&(FORMAT_VERSION + 1).to_le_bytes());
    reseal(&mut b);
    assert_eq!(open(&b), Err(Error::UnsupportedVersion { found: 2 }));
    assert_eq!(&small_blob()[..8], &MAGIC);
}

#[test]
fn trailing_bytes_are_ignored() {
    let mut b = small_blob();
    b.extend_from_slice(&[0xff; 100]);
    assert_eq!(open(&b), Ok(()));
}

/// Writes the schema of `config`, letting `edit` change a tensor's name/shape or drop it.
fn blob_with(
    config: &speal_core::ModelConfig,
    mut edit: impl FnMut(&str, Shape) -> Option<(String, Shape)>,
) -> Vec<u8> {
    let mut w = BlobWriter::new(*config).unwrap();
    let mut keys = Vec::new();
    schema::for_each_tensor(config, |k, s| keys.push((k.to_string(), s))).unwrap();
    for (name, shape) in keys {
        if let Some((n, s)) = edit(&name, shape) {
            let v = vec![0.5f32; s.numel().unwrap()];
            w.push(&n, s, DType::F32, &v).unwrap();
        }
    }
    w.finish().unwrap()
}

#[test]
fn shape_disagreeing_with_config_is_named() {
    let c = speal_core::Preset::GeoTransformer3DMatchSmall.config();
    let b = blob_with(&c, |n, s| {
        if n == "backbone.encoder2_2.KPConv.weights" {
            Some((n.into(), Shape::d3(15, 16, 15)))
        } else {
            Some((n.into(), s))
        }
    });
    match open(&b) {
        Err(Error::IllShapedTensor {
            key,
            expected,
            found,
        }) => {
            assert_eq!(key.to_string(), "backbone.encoder2_2.KPConv.weights");
            assert_eq!(key.scope, Scope::Encoder { stage: 1, block: 1 });
            assert_eq!(expected, Shape::d3(15, 16, 16));
            assert_eq!(found, Shape::d3(15, 16, 15));
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn missing_and_unexpected_tensors_are_named() {
    let c = speal_core::Preset::GeoTransformer3DMatchSmall.config();
    let b = blob_with(&c, |n, s| {
        (n != "transformer.out_proj.bias").then(|| (n.into(), s))
    });
    match open(&b) {
        Err(Error::MissingTensor { key }) => {
            assert_eq!(key.to_string(), "transformer.out_proj.bias")
        }
        other => panic!("{other:?}"),
    }
    // A SPEAL configuration over GeoTransformer weights lacks the skeleton tensors.
    let speal = speal_core::Preset::SpealKittiSmall.config();
    let b2 = blob_with(&speal, |n, s| {
        (!n.starts_with("sem.")).then(|| (n.into(), s))
    });
    match open(&b2) {
        Err(Error::MissingTensor { key }) => assert_eq!(key.to_string(), "sem.mlp.0.weight"),
        other => panic!("{other:?}"),
    }
    // Extra tensor: write the schema plus one more.
    let mut w = BlobWriter::new(c).unwrap();
    schema::for_each_tensor(&c, |k, s| {
        w.push(
            &k.to_string(),
            s,
            DType::F32,
            &vec![0.0; s.numel().unwrap()],
        )
        .unwrap();
    })
    .unwrap();
    w.push(
        "backbone.encoder9_9.KPConv.bias",
        Shape::d1(4),
        DType::F32,
        &[0.0; 4],
    )
    .unwrap();
    let b3 = w.finish().unwrap();
    let n = schema::counts(&c).unwrap().0 as u32;
    assert_eq!(open(&b3), Err(Error::UnexpectedTensor { entry: n }));
}

#[test]
fn invalid_config_in_a_sealed_blob_is_rejected() {
    // A foreign writer: valid framing and CRC around a configuration out of range.
    let mut c = speal_core::Preset::GeoTransformer3DMatchSmall.config();
    c.backbone.group_norm = 3;
    let mut header = postcard::to_allocvec(&c).unwrap();
    header.extend(postcard::to_allocvec(&0u32).unwrap());
    let b = sealed(&header);
    assert_eq!(
        open(&b),
        Err(Error::InvalidConfig {
            field: "backbone.group_norm"
        })
    );
    // A header cut short inside the configuration.
    let g = sealed(&header[..5]);
    assert_eq!(open(&g), Err(Error::MalformedHeader));
}

fn sealed(header: &[u8]) -> Vec<u8> {
    let p = Prefix {
        version: FORMAT_VERSION,
        header_len: header.len() as u32,
        payload_len: 0,
        crc: 0,
        reserved: 0,
    };
    let mut b = p.encode().to_vec();
    b.extend_from_slice(header);
    b.resize(p.payload_offset() as usize, 0);
    reseal(&mut b);
    b
}

#[test]
fn include_blob_is_64_byte_aligned() {
    static BYTES: &[u8] = speal_core::include_blob!("../../Cargo.toml");
    assert_eq!(BYTES.as_ptr() as usize % 64, 0);
    assert_eq!(BYTES, include_bytes!("../../Cargo.toml"));
}
