//! Point cloud loading: every format read from files made by an independent writer
//! (another crate's writer, or bytes laid out by hand here), plus malformed inputs.

use std::fs;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use speal_exporter::cloud::{Cloud, CloudError, CloudFormat, read_cloud, read_cloud_as};
use tempfile::TempDir;

// ---------------------------------------------------------------- helpers

fn tmp() -> TempDir {
    tempfile::tempdir().expect("temp dir")
}

fn write(dir: &TempDir, name: &str, bytes: &[u8]) -> PathBuf {
    let path = dir.path().join(name);
    fs::write(&path, bytes).expect("write fixture");
    path
}

fn read_ok(path: &Path) -> Cloud {
    match read_cloud(path) {
        Ok(cloud) => cloud,
        Err(e) => panic!("reading {} failed: {e}", path.display()),
    }
}

fn assert_points(cloud: &Cloud, expected: &[[f32; 3]]) {
    assert_eq!(
        cloud.points, expected,
        "points of a {:?} cloud",
        cloud.format
    );
}

/// Reads `path`, expects an error, checks it names the file and returns its message.
fn read_err(path: &Path) -> String {
    match read_cloud(path) {
        Ok(cloud) => panic!(
            "reading {} should fail, got {} points",
            path.display(),
            cloud.points.len()
        ),
        Err(e) => expect_names_file(&e, path),
    }
}

fn expect_names_file(e: &CloudError, path: &Path) -> String {
    let msg = e.to_string();
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .expect("file name");
    assert!(msg.contains(name), "error {msg:?} does not name {name}");
    msg
}

/// Every prefix of `bytes`, and `bytes` with single bytes flipped, read without panicking.
fn assert_never_panics(dir: &TempDir, name: &str, bytes: &[u8]) {
    let path = dir.path().join(name);
    let step = (bytes.len() / 200).max(1);
    for len in (0..bytes.len()).step_by(step) {
        fs::write(&path, bytes.get(..len).expect("prefix")).expect("write");
        let _ = read_cloud(&path);
    }
    for at in (0..bytes.len()).step_by(step) {
        for flip in [0x01u8, 0x80, 0xff] {
            let mut damaged = bytes.to_vec();
            if let Some(b) = damaged.get_mut(at) {
                *b ^= flip;
            }
            fs::write(&path, &damaged).expect("write");
            let _ = read_cloud(&path);
        }
    }
}

fn le32(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

// ---------------------------------------------------------------- format detection

#[test]
fn format_from_extension_is_case_insensitive() {
    let cases = [
        ("a.ply", Some(CloudFormat::Ply)),
        ("a.PLY", Some(CloudFormat::Ply)),
        ("dir/b.Pcd", Some(CloudFormat::Pcd)),
        ("c.las", Some(CloudFormat::Las)),
        ("c.LaZ", Some(CloudFormat::Las)),
        ("000000.bin", Some(CloudFormat::KittiBin)),
        ("d.NPY", Some(CloudFormat::Npy)),
        ("e.xyz", Some(CloudFormat::Xyz)),
        ("e.TXT", Some(CloudFormat::Xyz)),
        ("f.obj", None),
        ("no_extension", None),
        ("ply", None),
    ];
    for (path, expected) in cases {
        assert_eq!(CloudFormat::from_path(Path::new(path)), expected, "{path}");
    }
    assert_eq!(CloudFormat::Ply.name(), "PLY");
    assert_eq!(CloudFormat::KittiBin.name(), "KITTI bin");
}

#[test]
fn unknown_extension_is_an_error() {
    let dir = tmp();
    let path = write(&dir, "scan.obj", b"v 1 2 3\n");
    let msg = read_err(&path);
    assert!(msg.contains("unknown point cloud file extension"), "{msg}");
    assert!(matches!(
        read_cloud(&path),
        Err(CloudError::UnknownExtension { .. })
    ));
}

#[test]
fn missing_file_is_an_error() {
    let dir = tmp();
    let path = dir.path().join("does_not_exist.ply");
    let msg = read_err(&path);
    assert!(msg.contains("cannot read file"), "{msg}");
    match read_cloud(&path) {
        Err(CloudError::Io { error, .. }) => {
            assert_eq!(error.kind(), std::io::ErrorKind::NotFound);
        }
        other => panic!("expected an I/O error, got {other:?}"),
    }
}

#[test]
fn directory_is_an_error() {
    let dir = tmp();
    let path = dir.path().join("cloud.xyz");
    fs::create_dir(&path).expect("mkdir");
    read_err(&path);
}

#[test]
fn empty_file_is_an_error_for_every_format() {
    let dir = tmp();
    for name in [
        "e.ply", "e.pcd", "e.las", "e.laz", "e.bin", "e.npy", "e.xyz", "e.txt",
    ] {
        let path = write(&dir, name, b"");
        let msg = read_err(&path);
        assert!(msg.contains("empty"), "{msg}");
    }
}

#[test]
fn read_cloud_as_ignores_the_extension() {
    let dir = tmp();
    let path = write(&dir, "points.dat", b"1 2 3\n4 5 6\n");
    let cloud = read_cloud_as(&path, CloudFormat::Xyz).expect("read as xyz");
    assert_eq!(cloud.format, CloudFormat::Xyz);
    assert_points(&cloud, &[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
}

// ---------------------------------------------------------------- PLY

#[test]
fn ply_ascii_with_extra_property_and_faces() {
    let dir = tmp();
    let text = "ply\n\
format ascii 1.0\n\
comment made by hand\n\
element vertex 3\n\
property float x\n\
property float y\n\
property float z\n\
property uchar intensity\n\
element face 1\n\
property list uchar int vertex_indices\n\
end_header\n\
0.5 -1.25 3 17\n\
1e-3 2.5 -7.75 0\n\
100 200 300 255\n\
3 0 1 2\n";
    let path = write(&dir, "ascii.ply", text.as_bytes());
    let cloud = read_ok(&path);
    assert_eq!(cloud.format, CloudFormat::Ply);
    assert_eq!(cloud.dropped_non_finite, 0);
    assert_points(
        &cloud,
        &[[0.5, -1.25, 3.0], [1e-3, 2.5, -7.75], [100.0, 200.0, 300.0]],
    );
}

#[test]
fn ply_binary_little_endian_double_vertex_with_intensity() {
    let dir = tmp();
    let mut bytes = b"ply\n\
format binary_little_endian 1.0\n\
element vertex 2\n\
property double x\n\
property double y\n\
property double z\n\
property float intensity\n\
end_header\n"
        .to_vec();
    for (p, intensity) in [([1.5f64, -2.0, 1e6], 0.25f32), ([0.1, 0.2, 0.3], 9.0)] {
        for c in p {
            bytes.extend_from_slice(&c.to_le_bytes());
        }
        bytes.extend_from_slice(&intensity.to_le_bytes());
    }
    let path = write(&dir, "binary_le.ply", &bytes);
    let cloud = read_ok(&path);
    assert_points(
        &cloud,
        &[
            [1.5, -2.0, 1e6],
            [0.1f64 as f32, 0.2f64 as f32, 0.3f64 as f32],
        ],
    );
}

#[test]
fn ply_binary_big_endian_skips_elements_before_vertex() {
    let dir = tmp();
    let mut bytes = b"ply\n\
format binary_big_endian 1.0\n\
element camera 1\n\
property float view_px\n\
property list uchar short tags\n\
element vertex 2\n\
property uchar red\n\
property float x\n\
property float y\n\
property float z\n\
end_header\n"
        .to_vec();
    bytes.extend_from_slice(&7.0f32.to_be_bytes());
    bytes.push(2);
    bytes.extend_from_slice(&1i16.to_be_bytes());
    bytes.extend_from_slice(&2i16.to_be_bytes());
    for (red, p) in [(255u8, [1.0f32, 2.0, 3.0]), (0, [-4.5, 0.0, 6.25])] {
        bytes.push(red);
        for c in p {
            bytes.extend_from_slice(&c.to_be_bytes());
        }
    }
    let path = write(&dir, "binary_be.ply", &bytes);
    assert_points(&read_ok(&path), &[[1.0, 2.0, 3.0], [-4.5, 0.0, 6.25]]);
}

#[test]
fn ply_written_by_ply_rs_with_integer_and_double_coordinates() {
    use ply_rs_bw::ply::{
        Addable, DefaultElement, ElementDef, Encoding, Ply, Property, PropertyDef, PropertyType,
        ScalarType,
    };
    use ply_rs_bw::writer::Writer;

    let dir = tmp();
    for (encoding, name) in [
        (Encoding::Ascii, "writer_ascii.ply"),
        (Encoding::BinaryLittleEndian, "writer_le.ply"),
        (Encoding::BinaryBigEndian, "writer_be.ply"),
    ] {
        let mut ply = Ply::<DefaultElement>::new();
        ply.header.encoding = encoding;
        let mut vertex = ElementDef::new("vertex".to_string());
        for (prop, ty) in [
            ("x", ScalarType::Int),
            ("y", ScalarType::UShort),
            ("z", ScalarType::Double),
            ("intensity", ScalarType::UChar),
        ] {
            vertex
                .properties
                .add(PropertyDef::new(prop.to_string(), PropertyType::Scalar(ty)));
        }
        ply.header.elements.add(vertex);
        let mut vertices = Vec::new();
        for (x, y, z) in [(-3i32, 7u16, 0.125f64), (40_000, 65_535, -1e-2)] {
            let mut v = DefaultElement::new();
            v.insert("x".to_string(), Property::Int(x));
            v.insert("y".to_string(), Property::UShort(y));
            v.insert("z".to_string(), Property::Double(z));
            v.insert("intensity".to_string(), Property::UChar(9));
            vertices.push(v);
        }
        ply.payload.insert("vertex".to_string(), vertices);
        let mut bytes = Vec::new();
        Writer::new()
            .write_ply(&mut bytes, &mut ply)
            .expect("write ply");
        let path = write(&dir, name, &bytes);
        assert_points(
            &read_ok(&path),
            &[[-3.0, 7.0, 0.125], [40_000.0, 65_535.0, -1e-2f64 as f32]],
        );
    }
}

#[test]
fn ply_huge_zero_size_element_is_skipped() {
    let dir = tmp();
    let mut bytes = b"ply\n\
format binary_little_endian 1.0\n\
element marker 1000000000000\n\
element vertex 1\n\
property float x\n\
property float y\n\
property float z\n\
end_header\n"
        .to_vec();
    bytes.extend(le32(&[1.0, 2.0, 3.0]));
    let path = write(&dir, "marker.ply", &bytes);
    assert_points(&read_ok(&path), &[[1.0, 2.0, 3.0]]);
}

#[test]
fn ply_non_finite_points_are_dropped_and_counted() {
    let dir = tmp();
    let mut bytes = b"ply\n\
format binary_little_endian 1.0\n\
element vertex 4\n\
property float x\n\
property float y\n\
property double z\n\
end_header\n"
        .to_vec();
    for (x, y, z) in [
        (1.0f32, 2.0f32, 3.0f64),
        (f32::NAN, 0.0, 0.0),
        (0.0, 0.0, 1e300), // overflows f32
        (4.0, 5.0, 6.0),
    ] {
        bytes.extend_from_slice(&x.to_le_bytes());
        bytes.extend_from_slice(&y.to_le_bytes());
        bytes.extend_from_slice(&z.to_le_bytes());
    }
    let path = write(&dir, "nan.ply", &bytes);
    let cloud = read_ok(&path);
    assert_points(&cloud, &[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
    assert_eq!(cloud.dropped_non_finite, 2);
}

#[test]
fn ply_with_no_vertices_is_an_empty_cloud() {
    let dir = tmp();
    let text = "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n\
property float y\nproperty float z\nend_header\n";
    let path = write(&dir, "empty.ply", text.as_bytes());
    let cloud = read_ok(&path);
    assert!(cloud.points.is_empty());
    assert_eq!(cloud.dropped_non_finite, 0);
}

#[test]
fn ply_malformed_files_are_errors() {
    let dir = tmp();
    let header = "ply\nformat binary_little_endian 1.0\nelement vertex 3\n\
property float x\nproperty float y\nproperty float z\nend_header\n";
    let mut truncated = header.as_bytes().to_vec();
    truncated.extend(le32(&[1.0, 2.0, 3.0, 4.0]));
    let cases: [(&str, Vec<u8>); 5] = [
        ("not_ply.ply", b"hello world\n1 2 3\n".to_vec()),
        ("truncated.ply", truncated),
        (
            "no_z.ply",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n"
                .to_vec(),
        ),
        (
            "no_vertex.ply",
            b"ply\nformat ascii 1.0\nelement point 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n"
                .to_vec(),
        ),
        (
            "bad_ascii.ply",
            b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n4 five 6\n"
                .to_vec(),
        ),
    ];
    for (name, bytes) in cases {
        let path = write(&dir, name, &bytes);
        let msg = read_err(&path);
        assert!(msg.contains("PLY"), "{msg}");
    }
}

#[test]
fn ply_damaged_files_never_panic() {
    let dir = tmp();
    let mut bytes = b"ply\nformat binary_little_endian 1.0\nelement vertex 3\n\
property float x\nproperty float y\nproperty double z\nelement face 1\n\
property list uchar int vertex_indices\nend_header\n"
        .to_vec();
    for i in 0..3 {
        bytes.extend(le32(&[i as f32, 1.0]));
        bytes.extend_from_slice(&2.0f64.to_le_bytes());
    }
    bytes.push(3);
    for i in 0..3i32 {
        bytes.extend_from_slice(&i.to_le_bytes());
    }
    assert_never_panics(&dir, "damaged.ply", &bytes);
}

// ---------------------------------------------------------------- PCD

fn write_pcd(path: &Path, kind: pcd_rs::DataKind, schema: &[(&str, pcd_rs::ValueKind)]) {
    use pcd_rs::{DynRecord, DynWriter, Field, Schema, ValueKind, WriterInit};

    let schema_iter = schema.iter().map(|&(name, kind)| (name, kind, 1u64));
    let mut writer: DynWriter<_> = WriterInit {
        width: 3,
        height: 1,
        viewpoint: Default::default(),
        data_kind: kind,
        schema: Some(Schema::from_iter(schema_iter)),
        version: None,
    }
    .create(path)
    .expect("pcd writer");
    let points = [
        [1.5f64, -2.25, 3.0],
        [0.1, 0.2, 0.3],
        [-1000.0, 0.0, 65_504.5],
    ];
    for (i, p) in points.iter().enumerate() {
        let mut xyz = p.iter();
        let fields = schema
            .iter()
            .map(|&(name, kind)| {
                let value = if matches!(name, "x" | "y" | "z") {
                    *xyz.next().expect("three coordinates")
                } else {
                    i as f64 + 10.0
                };
                match kind {
                    ValueKind::F32 => Field::F32(vec![value as f32]),
                    ValueKind::F64 => Field::F64(vec![value]),
                    ValueKind::U8 => Field::U8(vec![value as u8]),
                    ValueKind::U16 => Field::U16(vec![value as u16]),
                    ValueKind::I32 => Field::I32(vec![value as i32]),
                    other => panic!("test writer does not handle {other:?}"),
                }
            })
            .collect();
        writer.push(&DynRecord(fields)).expect("push");
    }
    writer.finish().expect("finish");
}

fn pcd_expected() -> Vec<[f32; 3]> {
    vec![
        [1.5, -2.25, 3.0],
        [0.1f64 as f32, 0.2f64 as f32, 0.3f64 as f32],
        [-1000.0, 0.0, 65_504.5],
    ]
}

#[test]
fn pcd_ascii_written_by_pcd_rs_with_extra_field() {
    use pcd_rs::{DataKind, ValueKind};
    let dir = tmp();
    let path = dir.path().join("ascii.pcd");
    write_pcd(
        &path,
        DataKind::Ascii,
        &[
            ("x", ValueKind::F32),
            ("y", ValueKind::F32),
            ("z", ValueKind::F32),
            ("intensity", ValueKind::F32),
        ],
    );
    let cloud = read_ok(&path);
    assert_eq!(cloud.format, CloudFormat::Pcd);
    assert_points(&cloud, &pcd_expected());
}

#[test]
fn pcd_binary_written_by_pcd_rs_with_f64_and_leading_field() {
    use pcd_rs::{DataKind, ValueKind};
    let dir = tmp();
    let path = dir.path().join("binary.pcd");
    write_pcd(
        &path,
        DataKind::Binary,
        &[
            ("ring", ValueKind::U16),
            ("x", ValueKind::F64),
            ("y", ValueKind::F64),
            ("z", ValueKind::F64),
            ("label", ValueKind::I32),
        ],
    );
    assert_points(&read_ok(&path), &pcd_expected());
}

#[test]
fn pcd_binary_compressed_written_by_pcd_rs() {
    use pcd_rs::{DataKind, ValueKind};
    let dir = tmp();
    let path = dir.path().join("compressed.pcd");
    write_pcd(
        &path,
        DataKind::BinaryCompressed,
        &[
            ("x", ValueKind::F32),
            ("y", ValueKind::F32),
            ("z", ValueKind::F32),
            ("intensity", ValueKind::U8),
        ],
    );
    assert_points(&read_ok(&path), &pcd_expected());
}

#[test]
fn pcd_hand_made_ascii_with_reordered_fields_and_nan() {
    let dir = tmp();
    let text = "# .PCD v0.7 - Point Cloud Data file format\n\
VERSION 0.7\n\
FIELDS intensity z y x\n\
SIZE 1 4 4 8\n\
TYPE U F F F\n\
COUNT 1 1 1 1\n\
WIDTH 3\n\
HEIGHT 1\n\
VIEWPOINT 0 0 0 1 0 0 0\n\
POINTS 3\n\
DATA ascii\n\
5 3 2 1\n\
6 nan 0 0\n\
7 -0.5 0.25 10.125\n";
    let path = write(&dir, "hand.pcd", text.as_bytes());
    let cloud = read_ok(&path);
    assert_points(&cloud, &[[1.0, 2.0, 3.0], [10.125, 0.25, -0.5]]);
    assert_eq!(cloud.dropped_non_finite, 1);
}

#[test]
fn pcd_hand_made_binary_with_padding_field() {
    let dir = tmp();
    let mut bytes = b"VERSION 0.7\n\
FIELDS _ x y z rgb\n\
SIZE 4 4 4 8 4\n\
TYPE F F F F U\n\
COUNT 2 1 1 1 1\n\
WIDTH 2\n\
HEIGHT 1\n\
POINTS 2\n\
DATA binary\n"
        .to_vec();
    for (x, y, z) in [(1.5f32, 2.5f32, 3.5f64), (-1.0, 0.0, 1e-3)] {
        bytes.extend(le32(&[99.0, 98.0, x, y]));
        bytes.extend_from_slice(&z.to_le_bytes());
        bytes.extend_from_slice(&0x00ff_8800u32.to_le_bytes());
    }
    let path = write(&dir, "padded.pcd", &bytes);
    assert_points(
        &read_ok(&path),
        &[[1.5, 2.5, 3.5], [-1.0, 0.0, 1e-3f64 as f32]],
    );
}

#[test]
fn pcd_with_no_points_is_an_empty_cloud() {
    let dir = tmp();
    let text = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n\
WIDTH 0\nHEIGHT 1\nPOINTS 0\nDATA ascii\n";
    let path = write(&dir, "empty.pcd", text.as_bytes());
    assert!(read_ok(&path).points.is_empty());
}

#[test]
fn pcd_malformed_files_are_errors() {
    let dir = tmp();
    let head = |fields: &str, size: &str, ty: &str, points: u32, data: &str| {
        format!(
            "VERSION 0.7\nFIELDS {fields}\nSIZE {size}\nTYPE {ty}\nCOUNT 1 1 1\n\
WIDTH {points}\nHEIGHT 1\nPOINTS {points}\nDATA {data}\n"
        )
        .into_bytes()
    };
    let mut truncated = head("x y z", "4 4 4", "F F F", 10, "binary");
    truncated.extend(le32(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]));
    let mut bad_compressed = head("x y z", "4 4 4", "F F F", 1000, "binary_compressed");
    bad_compressed.extend_from_slice(&8u32.to_le_bytes());
    bad_compressed.extend_from_slice(&4_000_000_000u32.to_le_bytes());
    bad_compressed.extend_from_slice(&[0; 8]);
    let mut int_xyz = head("x y z", "4 4 4", "I I I", 1, "ascii");
    int_xyz.extend_from_slice(b"1 2 3\n");
    let mut no_z = head("x y w", "4 4 4", "F F F", 1, "ascii");
    no_z.extend_from_slice(b"1 2 3\n");
    let mut bad_ascii = head("x y z", "4 4 4", "F F F", 2, "ascii");
    bad_ascii.extend_from_slice(b"1 2 3\n4 5\n");
    let cases = [
        ("garbage.pcd", b"this is not a pcd file\n".to_vec()),
        ("truncated.pcd", truncated),
        ("bad_compressed.pcd", bad_compressed),
        ("int_xyz.pcd", int_xyz),
        ("no_z.pcd", no_z),
        ("bad_ascii.pcd", bad_ascii),
    ];
    for (name, bytes) in cases {
        let path = write(&dir, name, &bytes);
        let msg = read_err(&path);
        assert!(msg.contains("PCD"), "{msg}");
    }
}

#[test]
fn pcd_damaged_files_never_panic() {
    use pcd_rs::{DataKind, ValueKind};
    let dir = tmp();
    let schema = [
        ("x", ValueKind::F32),
        ("y", ValueKind::F32),
        ("z", ValueKind::F32),
        ("intensity", ValueKind::U8),
    ];
    for (kind, name) in [
        (DataKind::Ascii, "a.pcd"),
        (DataKind::Binary, "b.pcd"),
        (DataKind::BinaryCompressed, "c.pcd"),
    ] {
        let path = dir.path().join(name);
        write_pcd(&path, kind, &schema);
        let bytes = fs::read(&path).expect("read back");
        assert_never_panics(&dir, name, &bytes);
    }
}

// ---------------------------------------------------------------- LAS / LAZ

const LAS_POINTS: [[f64; 3]; 3] = [
    [1000.25, 2000.5, -3.75],
    [1001.0, 1999.99, 0.0],
    [999.01, 2000.0, 12.34],
];

fn write_las(path: &Path, compressed: bool) {
    use las::{Builder, Point, Transform, Vector, Writer};

    let mut builder = Builder::from((1, 2));
    builder.point_format.is_compressed = compressed;
    builder.transforms = Vector {
        x: Transform {
            scale: 0.01,
            offset: 1000.0,
        },
        y: Transform {
            scale: 0.01,
            offset: 2000.0,
        },
        z: Transform {
            scale: 0.01,
            offset: 0.0,
        },
    };
    let header = builder.into_header().expect("las header");
    let mut writer = Writer::from_path(path, header).expect("las writer");
    for (i, [x, y, z]) in LAS_POINTS.into_iter().enumerate() {
        writer
            .write_point(Point {
                x,
                y,
                z,
                intensity: 100 + i as u16,
                ..Default::default()
            })
            .expect("write point");
    }
    writer.close().expect("close");
}

/// The coordinates as the file stores them: integer steps of the 0.01 scale plus offset.
fn las_expected() -> Vec<[f32; 3]> {
    let offsets = [1000.0, 2000.0, 0.0];
    LAS_POINTS
        .iter()
        .map(|p| {
            let mut out = [0.0f32; 3];
            for ((o, &c), off) in out.iter_mut().zip(p).zip(offsets) {
                let raw = ((c - off) / 0.01).round();
                *o = (0.01 * raw + off) as f32;
                assert!((f64::from(*o) - c).abs() < 1e-3);
            }
            out
        })
        .collect()
}

#[test]
fn las_written_by_las_crate() {
    let dir = tmp();
    let path = dir.path().join("scan.las");
    write_las(&path, false);
    let cloud = read_ok(&path);
    assert_eq!(cloud.format, CloudFormat::Las);
    assert_points(&cloud, &las_expected());
}

#[test]
fn laz_written_by_las_crate() {
    let dir = tmp();
    let path = dir.path().join("scan.LAZ");
    write_las(&path, true);
    let bytes = fs::read(&path).expect("read back");
    let plain = dir.path().join("plain.las");
    write_las(&plain, false);
    assert_ne!(
        bytes,
        fs::read(&plain).expect("read back"),
        "LAZ is compressed"
    );
    assert_points(&read_ok(&path), &las_expected());
}

#[test]
fn las_malformed_files_are_errors() {
    let dir = tmp();
    let path = dir.path().join("good.las");
    write_las(&path, false);
    let good = fs::read(&path).expect("read back");
    let lazpath = dir.path().join("good.laz");
    write_las(&lazpath, true);
    let good_laz = fs::read(&lazpath).expect("read back");
    let cases = [
        ("garbage.las", b"LASF but not really a las file".to_vec()),
        ("truncated.las", good[..good.len() - 10].to_vec()),
        ("header_only.las", good[..100].to_vec()),
        ("garbage.laz", vec![0x42; 400]),
        ("truncated.laz", good_laz[..good_laz.len() - 20].to_vec()),
    ];
    for (name, bytes) in cases {
        let path = write(&dir, name, &bytes);
        let msg = read_err(&path);
        assert!(msg.contains("LAS"), "{msg}");
    }
}

#[test]
fn las_damaged_files_never_panic() {
    let dir = tmp();
    for (compressed, name) in [(false, "d.las"), (true, "d.laz")] {
        let path = dir.path().join(name);
        write_las(&path, compressed);
        let bytes = fs::read(&path).expect("read back");
        assert_never_panics(&dir, name, &bytes);
    }
}

// ---------------------------------------------------------------- KITTI bin

#[test]
fn kitti_bin_hand_made_with_nan_point() {
    let dir = tmp();
    let bytes = le32(&[
        1.0,
        -2.5,
        0.125,
        0.9, // x y z reflectance
        f32::NAN,
        1.0,
        1.0,
        0.5,
        12.75,
        0.0,
        -1.5,
        0.0,
        3.0,
        f32::INFINITY,
        0.0,
        0.1,
    ]);
    let path = write(&dir, "000042.bin", &bytes);
    let cloud = read_ok(&path);
    assert_eq!(cloud.format, CloudFormat::KittiBin);
    assert_points(&cloud, &[[1.0, -2.5, 0.125], [12.75, 0.0, -1.5]]);
    assert_eq!(cloud.dropped_non_finite, 2);
}

#[test]
fn kitti_bin_length_not_multiple_of_16_is_an_error() {
    let dir = tmp();
    let mut bytes = le32(&[1.0, 2.0, 3.0, 0.5]);
    bytes.extend_from_slice(&[0, 0, 0, 0]);
    let path = write(&dir, "odd.bin", &bytes);
    let msg = read_err(&path);
    assert!(msg.contains("multiple of 16"), "{msg}");
    assert!(msg.contains("20 bytes"), "{msg}");
}

// ---------------------------------------------------------------- NPY

/// An `.npy` file laid out by hand (format version 1.0).
fn npy_bytes(descr: &str, fortran: bool, shape: &str, data: &[u8]) -> Vec<u8> {
    let fortran = if fortran { "True" } else { "False" };
    let mut header =
        format!("{{'descr': '{descr}', 'fortran_order': {fortran}, 'shape': {shape}, }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    bytes.extend_from_slice(data);
    bytes
}

#[test]
fn npy_f32_n_by_3_written_by_npyz() {
    use npyz::WriterBuilder;
    let dir = tmp();
    let path = dir.path().join("points.npy");
    let file = fs::File::create(&path).expect("create");
    let mut writer = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&[3, 3])
        .writer(BufWriter::new(file))
        .begin_nd()
        .expect("npy writer");
    writer
        .extend([1.0f32, 2.0, 3.0, -4.5, 5.25, -6.0, 0.0, 1e-7, 1e7])
        .expect("write");
    writer.finish().expect("finish");
    let cloud = read_ok(&path);
    assert_eq!(cloud.format, CloudFormat::Npy);
    assert_points(
        &cloud,
        &[[1.0, 2.0, 3.0], [-4.5, 5.25, -6.0], [0.0, 1e-7, 1e7]],
    );
}

#[test]
fn npy_f64_n_by_4_hand_made_takes_first_three_columns() {
    let dir = tmp();
    let values = [
        1.0f64,
        2.0,
        3.0,
        99.0, //
        0.1,
        -0.2,
        0.3,
        98.0, //
        f64::NAN,
        0.0,
        0.0,
        97.0, //
        1e300,
        0.0,
        0.0,
        96.0,
    ];
    let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let path = write(&dir, "f64.npy", &npy_bytes("<f8", false, "(4, 4)", &data));
    let cloud = read_ok(&path);
    assert_points(
        &cloud,
        &[
            [1.0, 2.0, 3.0],
            [0.1f64 as f32, -0.2f64 as f32, 0.3f64 as f32],
        ],
    );
    assert_eq!(cloud.dropped_non_finite, 2);
}

#[test]
fn npy_fortran_order_written_by_npyz() {
    use npyz::WriterBuilder;
    let dir = tmp();
    let path = dir.path().join("fortran.npy");
    let file = fs::File::create(&path).expect("create");
    let mut writer = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&[2, 4])
        .order(npyz::Order::Fortran)
        .writer(BufWriter::new(file))
        .begin_nd()
        .expect("npy writer");
    // Column-major: all x, then all y, then all z, then the extra column.
    writer
        .extend([1.0f64, 10.0, 2.0, 20.0, 3.0, 30.0, 7.0, 7.0])
        .expect("write");
    writer.finish().expect("finish");
    assert_points(&read_ok(&path), &[[1.0, 2.0, 3.0], [10.0, 20.0, 30.0]]);
}

#[test]
fn npy_big_endian_f32_hand_made() {
    let dir = tmp();
    let data: Vec<u8> = [1.5f32, -2.0, 3.25]
        .iter()
        .flat_map(|v| v.to_be_bytes())
        .collect();
    let path = write(&dir, "be.npy", &npy_bytes(">f4", false, "(1, 3)", &data));
    assert_points(&read_ok(&path), &[[1.5, -2.0, 3.25]]);
}

#[test]
fn npy_with_no_rows_is_an_empty_cloud() {
    let dir = tmp();
    let path = write(&dir, "empty.npy", &npy_bytes("<f4", false, "(0, 3)", &[]));
    assert!(read_ok(&path).points.is_empty());
}

#[test]
fn npy_wrong_dtype_is_an_error() {
    use npyz::WriterBuilder;
    let dir = tmp();
    let path = dir.path().join("ints.npy");
    let file = fs::File::create(&path).expect("create");
    let mut writer = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&[1, 3])
        .writer(BufWriter::new(file))
        .begin_nd()
        .expect("npy writer");
    writer.extend([1i32, 2, 3]).expect("write");
    writer.finish().expect("finish");
    let msg = read_err(&path);
    assert!(msg.contains("dtype"), "{msg}");
    assert!(msg.contains("<i4"), "{msg}");

    let half = write(
        &dir,
        "half.npy",
        &npy_bytes("<f2", false, "(1, 3)", &[0; 6]),
    );
    assert!(read_err(&half).contains("dtype"));
}

#[test]
fn npy_malformed_files_are_errors() {
    let dir = tmp();
    let three = le32(&[1.0, 2.0, 3.0]);
    let cases = [
        ("one_d.npy", npy_bytes("<f4", false, "(3,)", &three)),
        (
            "two_cols.npy",
            npy_bytes("<f4", false, "(1, 2)", &three[..8]),
        ),
        ("three_d.npy", npy_bytes("<f4", false, "(1, 1, 3)", &three)),
        ("truncated.npy", npy_bytes("<f4", false, "(2, 3)", &three)),
        (
            "huge_shape.npy",
            npy_bytes("<f4", false, "(4294967296, 4294967296, 3)", &three),
        ),
        (
            "huge_rows.npy",
            npy_bytes("<f4", false, "(6148914691236517205, 3)", &three),
        ),
        ("no_magic.npy", b"NUMPY not really".to_vec()),
        (
            "bad_header.npy",
            npy_bytes("<f4", false, "(1, 3", &three), // unbalanced tuple
        ),
    ];
    for (name, bytes) in cases {
        let path = write(&dir, name, &bytes);
        let msg = read_err(&path);
        assert!(msg.contains("NPY"), "{msg}");
    }
}

#[test]
fn npy_damaged_files_never_panic() {
    let dir = tmp();
    let data: Vec<u8> = (0..12).flat_map(|i| (i as f32).to_le_bytes()).collect();
    assert_never_panics(&dir, "d.npy", &npy_bytes("<f4", true, "(3, 4)", &data));
}

// ---------------------------------------------------------------- XYZ / TXT

#[test]
fn xyz_with_comments_blank_lines_and_extra_columns() {
    let dir = tmp();
    let text = "# x y z intensity\r\n\
\r\n\
1 2 3 0.5\r\n\
   // another comment\n\
\t-4.5\t5.25  -6e2   label\n\
\n\
7 8 9";
    let path = write(&dir, "scan.xyz", text.as_bytes());
    let cloud = read_ok(&path);
    assert_eq!(cloud.format, CloudFormat::Xyz);
    assert_points(
        &cloud,
        &[[1.0, 2.0, 3.0], [-4.5, 5.25, -600.0], [7.0, 8.0, 9.0]],
    );
}

#[test]
fn xyz_comma_separated_txt() {
    let dir = tmp();
    let text = "1.5,2.5,3.5\n-1, -2, -3, 255, 0, 0\n0.1,0.2,0.3\n";
    let path = write(&dir, "points.TXT", text.as_bytes());
    assert_points(
        &read_ok(&path),
        &[[1.5, 2.5, 3.5], [-1.0, -2.0, -3.0], [0.1, 0.2, 0.3]],
    );
}

#[test]
fn xyz_non_finite_points_are_dropped_and_counted() {
    let dir = tmp();
    let text = "nan 1 2\n1 2 3\ninf 0 0\n0 -infinity 0\n1e39 0 0\n4 5 6\n";
    let path = write(&dir, "nan.xyz", text.as_bytes());
    let cloud = read_ok(&path);
    assert_points(&cloud, &[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
    assert_eq!(cloud.dropped_non_finite, 4);
}

#[test]
fn xyz_only_comments_is_an_empty_cloud() {
    let dir = tmp();
    let path = write(
        &dir,
        "comments.xyz",
        b"# nothing here\n\n// still nothing\n",
    );
    let cloud = read_ok(&path);
    assert!(cloud.points.is_empty());
    assert_eq!(cloud.dropped_non_finite, 0);
}

#[test]
fn xyz_bad_line_is_an_error_with_its_line_number() {
    let dir = tmp();
    let path = write(&dir, "bad.xyz", b"# header\n1 2 3\n\n4 five 6\n7 8 9\n");
    let msg = read_err(&path);
    assert!(msg.contains("line 4"), "{msg}");
    assert!(msg.contains("five"), "{msg}");
    match read_cloud(&path) {
        Err(CloudError::BadLine { line, .. }) => assert_eq!(line, 4),
        other => panic!("expected a bad-line error, got {other:?}"),
    }

    let short = write(&dir, "short.txt", b"1 2 3\n1,2\n");
    let msg = read_err(&short);
    assert!(msg.contains("line 2"), "{msg}");
    assert!(msg.contains("at least 3"), "{msg}");

    let binary = write(&dir, "binary.xyz", b"1 2 3\n\xff\xfe\x00\n");
    assert!(read_err(&binary).contains("line 2"));
}

/// A LAS 1.4 extended VLR whose 64-bit length exceeds the file is refused before the `las`
/// crate allocates it (found by the `cloud_read` fuzz target: a 400-byte file made it
/// allocate gigabytes).
#[test]
fn las_extended_vlr_longer_than_the_file_is_an_error() {
    use las::{Builder, Point, Writer};
    let dir = tmp();
    let path = dir.path().join("evlr.las");
    let header = Builder::from((1, 4)).into_header().expect("las 1.4 header");
    let mut writer = Writer::from_path(&path, header).expect("las writer");
    writer
        .write_point(Point {
            x: 1.0,
            y: 2.0,
            z: 3.0,
            ..Default::default()
        })
        .expect("write point");
    writer.close().expect("close");
    let mut bytes = std::fs::read(&path).unwrap();
    let start = bytes.len() as u64;
    // An EVLR header (reserved, user id, record id, length, description) claiming 2^40 bytes.
    bytes.extend_from_slice(&[0; 20]);
    bytes.extend_from_slice(&(1u64 << 40).to_le_bytes());
    bytes.extend_from_slice(&[0; 32]);
    bytes[235..243].copy_from_slice(&start.to_le_bytes());
    bytes[243..247].copy_from_slice(&1u32.to_le_bytes());
    std::fs::write(&path, &bytes).unwrap();
    let msg = read_err(&path);
    assert!(msg.contains("extended VLR"), "{msg}");
}

/// An `.npy` header nested past any NumPy header is refused before the Python-literal parser
/// sees it (found by the `cloud_read` fuzz target: `{{{…` backtracked for minutes).
#[test]
fn npy_deeply_nested_header_is_an_error() {
    let dir = tmp();
    let text = format!("{}'descr': '<f4', 'shape': (1, 3), }}", "{".repeat(90));
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend_from_slice(&(text.len() as u16).to_le_bytes());
    bytes.extend_from_slice(text.as_bytes());
    bytes.extend_from_slice(&[0; 12]);
    let path = write(&dir, "nested.npy", &bytes);
    let start = std::time::Instant::now();
    let msg = read_err(&path);
    assert!(msg.contains("nests brackets"), "{msg}");
    assert!(start.elapsed().as_secs() < 5);
}

/// A LAZ file with variable-size chunks whose chunk table holds fewer points than its header
/// declares is refused before the `laz` crate's sequential decompressor indexes past the
/// table (found by the `cloud_read` fuzz target; the input is its regression file, whose
/// first byte picked the reader).
#[test]
fn laz_chunk_table_shorter_than_the_header_is_an_error() {
    let input = include_bytes!("../../fuzz/regressions/cloud_read/laz_chunk_table_short");
    let dir = tmp();
    let path = dir.path().join("short.laz");
    fs::write(&path, &input[1..]).unwrap();
    let msg = read_err(&path);
    assert!(msg.contains("chunk table"), "{msg}");
}
