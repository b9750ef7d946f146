//! The KITTI odometry layout (facts §1.2, §6.7):
//!
//! ```text
//! DIR/sequences/NN/velodyne/FFFFFF.bin   raw scans (f32 x, y, z, reflectance)
//! DIR/sequences/NN/calib.txt             `Tr:` 12 numbers, velodyne → camera 0 (3×4, row-major)
//! DIR/poses/NN.txt                       one 3×4 row-major camera-0 pose per frame
//! DIR/metadata/{train,val,test}.txt      optional pair lists (below)
//! ```
//!
//! Splits by sequence: train 00–05, val 06–07, test 08–10; sequences of the split that are not
//! under `sequences/` are left out (at least one must be there).
//!
//! **Pairs.** When `metadata/<split>.txt` exists it is the pair list: one pair per line,
//! `SEQ FRAME0 FRAME1`, optionally followed by the 12 (3×4) or 16 (4×4) row-major numbers of
//! the transform mapping FRAME1 into FRAME0's velodyne frame; `#` starts a comment. FRAME0 is
//! the reference, FRAME1 the source, as in the official lists (`metadata/*.pkl`, whose
//! `seq_id frame0 frame1 transform` fields this format carries; a converter is one line of
//! Python per entry: `print(d['seq_id'], d['frame0'], d['frame1'], *d['transform'].ravel())`).
//! Without a transform on the line it is computed from the poses. Without a list, pairs are
//! selected from the poses as the official protocol does: starting at frame 0, the source is
//! the current frame and the reference the first later frame (within 100 frames) whose scanner
//! position is at least 10 m away; the next pair starts at the frame after that reference, so
//! the pairs are chained and the reference is always the later frame. (The official lists hold
//! ICP-refined transforms, facts §1.2; pose-derived ground truth is the raw odometry.)
//!
//! **Ground truth** from poses, in the velodyne frame: with `P_k` the camera-0 pose of frame k
//! and `Tr` the velodyne → camera calibration, the scanner pose is `V_k = P_k · Tr` and the
//! transform mapping the source into the reference is `V_ref⁻¹ · V_src`.
//!
//! Scans are loaded raw and voxel-downsampled ([`super::voxel_downsample`], 0.3 m by default,
//! the stage-0 grid of the KITTI models, facts §1.1) before they reach the engine.

use std::path::{Path, PathBuf};

use serde_json::{Map, Value, json};

use super::{DatasetError, PairEntry, Split};
use crate::geometry::{self, IDENTITY, Matrix4};

/// Minimum distance between the scanner positions of a selected pair, metres (facts §6.7).
pub const MIN_DISTANCE_M: f64 = 10.0;
/// How many frames after the source the reference is looked for.
pub const SEARCH_WINDOW: usize = 100;

/// The sequences of `split`.
pub fn sequences(split: Split) -> &'static [u32] {
    match split {
        Split::Train => &[0, 1, 2, 3, 4, 5],
        Split::Val => &[6, 7],
        Split::Test => &[8, 9, 10],
    }
}

/// Whether `dir` looks like the KITTI odometry layout (`sequences/` beside `poses/` or
/// `metadata/`).
pub fn detect(dir: &Path) -> bool {
    dir.join("sequences").is_dir() && (dir.join("poses").is_dir() || dir.join("metadata").is_dir())
}

fn layout(path: &Path, reason: impl Into<String>) -> DatasetError {
    DatasetError::Layout {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

fn numbers(path: &Path, line_no: usize, text: &str) -> Result<Vec<f64>, DatasetError> {
    text.split_whitespace()
        .map(|tok| {
            tok.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| {
                    layout(
                        path,
                        format!("line {line_no}: `{tok}` is not a finite number"),
                    )
                })
        })
        .collect()
}

fn matrix(values: &[f64]) -> Matrix4 {
    let mut m = IDENTITY;
    for (i, row) in m.iter_mut().enumerate().take(values.len() / 4) {
        row.copy_from_slice(&values[i * 4..i * 4 + 4]);
    }
    m
}

/// Reads a poses file: one 3×4 row-major matrix per line (blank lines skipped).
pub fn read_poses(path: &Path) -> Result<Vec<Matrix4>, DatasetError> {
    let text =
        std::fs::read_to_string(path).map_err(|e| layout(path, format!("cannot read: {e}")))?;
    let mut poses = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v = numbers(path, i + 1, line)?;
        if v.len() != 12 {
            return Err(layout(
                path,
                format!(
                    "line {}: {} numbers, expected 12 (a 3×4 pose)",
                    i + 1,
                    v.len()
                ),
            ));
        }
        poses.push(matrix(&v));
    }
    if poses.is_empty() {
        return Err(layout(path, "no poses"));
    }
    Ok(poses)
}

/// Reads `Tr` (velodyne → camera 0) from a sequence's `calib.txt`.
pub fn read_calibration(path: &Path) -> Result<Matrix4, DatasetError> {
    let text =
        std::fs::read_to_string(path).map_err(|e| layout(path, format!("cannot read: {e}")))?;
    for (i, line) in text.lines().enumerate() {
        if let Some(rest) = line.trim_start().strip_prefix("Tr:") {
            let v = numbers(path, i + 1, rest)?;
            if v.len() != 12 {
                return Err(layout(
                    path,
                    format!("line {}: `Tr:` needs 12 numbers", i + 1),
                ));
            }
            return Ok(matrix(&v));
        }
    }
    Err(layout(
        path,
        "no `Tr:` line (velodyne → camera calibration)",
    ))
}

/// The scanner poses `V_k = P_k · Tr` of a sequence.
fn scanner_poses(dir: &Path, seq: u32) -> Result<Vec<Matrix4>, DatasetError> {
    let poses = read_poses(&dir.join("poses").join(format!("{seq:02}.txt")))?;
    let tr = read_calibration(&seq_dir(dir, seq).join("calib.txt"))?;
    Ok(poses.iter().map(|p| geometry::compose(p, &tr)).collect())
}

/// The transform mapping scanner frame `src` into scanner frame `reference`.
pub fn relative(scanner: &[Matrix4], reference: usize, src: usize) -> Matrix4 {
    geometry::compose(&geometry::inverse(&scanner[reference]), &scanner[src])
}

/// Chained pair selection from scanner poses (module docs): `(reference, source)` frames.
pub fn select_pairs(scanner: &[Matrix4]) -> Vec<(usize, usize)> {
    let pos = |k: usize| [scanner[k][0][3], scanner[k][1][3], scanner[k][2][3]];
    let dist2 = |a: [f64; 3], b: [f64; 3]| (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>();
    let mut pairs = Vec::new();
    let mut cur = 0;
    while cur < scanner.len() {
        let end = (cur + SEARCH_WINDOW + 1).min(scanner.len());
        let found = (cur + 1..end).find(|&j| dist2(pos(cur), pos(j)) >= MIN_DISTANCE_M.powi(2));
        match found {
            Some(j) => {
                pairs.push((j, cur));
                cur = j + 1;
            }
            None => cur += 1,
        }
    }
    pairs
}

fn seq_dir(dir: &Path, seq: u32) -> PathBuf {
    dir.join("sequences").join(format!("{seq:02}"))
}

fn scan_path(seq: u32, frame: usize) -> String {
    format!("sequences/{seq:02}/velodyne/{frame:06}.bin")
}

fn entry(seq: u32, reference: usize, src: usize, transform: Matrix4) -> PairEntry {
    let mut extra = Map::new();
    extra.insert("seq".into(), json!(seq));
    extra.insert("ref_frame".into(), json!(reference));
    extra.insert("src_frame".into(), json!(src));
    PairEntry {
        id: format!("{seq:02}/{reference:06}_{src:06}"),
        ref_path: scan_path(seq, reference),
        src_path: scan_path(seq, src),
        transform,
        extra,
    }
}

/// One line of a pair list.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ListedPair {
    /// Sequence.
    pub seq: u32,
    /// Reference frame (FRAME0).
    pub frame0: usize,
    /// Source frame (FRAME1).
    pub frame1: usize,
    /// The transform of the line, if it has one.
    pub transform: Option<Matrix4>,
}

/// Reads a pair list (module docs) of `split`.
pub fn read_pair_list(path: &Path, split: Split) -> Result<Vec<ListedPair>, DatasetError> {
    let text =
        std::fs::read_to_string(path).map_err(|e| layout(path, format!("cannot read: {e}")))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("");
        if line.trim().is_empty() {
            continue;
        }
        let v = numbers(path, i + 1, line)?;
        let bad = |why: &str| layout(path, format!("line {}: {why}", i + 1));
        if !matches!(v.len(), 3 | 15 | 19) {
            return Err(bad(
                "expected `SEQ FRAME0 FRAME1` and optionally 12 or 16 transform numbers",
            ));
        }
        let int = |x: f64| (x >= 0.0 && x.fract() == 0.0 && x < 1e9).then_some(x as usize);
        let (Some(seq), Some(f0), Some(f1)) = (int(v[0]), int(v[1]), int(v[2])) else {
            return Err(bad("SEQ, FRAME0 and FRAME1 must be whole numbers ≥ 0"));
        };
        let seq = seq as u32;
        if !sequences(split).contains(&seq) {
            return Err(bad(&format!(
                "sequence {seq:02} is not in the {} split",
                split.name()
            )));
        }
        let t = (v.len() > 3).then(|| matrix(&v[3..]));
        if let Some(t) = t
            && !geometry::is_rigid(&t, 1e-4)
        {
            return Err(bad("the transform is not rigid"));
        }
        out.push(ListedPair {
            seq,
            frame0: f0,
            frame1: f1,
            transform: t,
        });
    }
    Ok(out)
}

/// The pairs of `split` under `dir`.
pub fn pairs(dir: &Path, split: Split) -> Result<Vec<PairEntry>, DatasetError> {
    let present: Vec<u32> = sequences(split)
        .iter()
        .copied()
        .filter(|&s| seq_dir(dir, s).is_dir())
        .collect();
    if present.is_empty() {
        return Err(layout(
            &dir.join("sequences"),
            format!(
                "none of the {} sequences ({}) is there",
                split.name(),
                sequences(split)
                    .iter()
                    .map(|s| format!("{s:02}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        ));
    }
    let list = dir.join("metadata").join(format!("{}.txt", split.name()));
    let mut out = Vec::new();
    if list.is_file() {
        let mut poses: std::collections::BTreeMap<u32, Vec<Matrix4>> = Default::default();
        for ListedPair {
            seq,
            frame0: f0,
            frame1: f1,
            transform: t,
        } in read_pair_list(&list, split)?
        {
            if !present.contains(&seq) {
                continue;
            }
            let t = match t {
                Some(t) => t,
                None => {
                    if let std::collections::btree_map::Entry::Vacant(e) = poses.entry(seq) {
                        e.insert(scanner_poses(dir, seq)?);
                    }
                    let scanner = &poses[&seq];
                    if f0.max(f1) >= scanner.len() {
                        return Err(layout(
                            &list,
                            format!("sequence {seq:02}: frame {} has no pose", f0.max(f1)),
                        ));
                    }
                    relative(scanner, f0, f1)
                }
            };
            out.push(entry(seq, f0, f1, t));
        }
        return Ok(out);
    }
    for seq in present {
        let scanner = scanner_poses(dir, seq)?;
        for (r, s) in select_pairs(&scanner) {
            out.push(entry(seq, r, s, relative(&scanner, r, s)));
        }
    }
    Ok(out)
}

/// Extra keys of a pair, for callers that want the frames back.
pub fn frames(e: &PairEntry) -> Option<(u64, u64, u64)> {
    let g = |k: &str| e.extra.get(k).and_then(Value::as_u64);
    Some((g("seq")?, g("ref_frame")?, g("src_frame")?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::axis_angle;

    fn write_row(m: &Matrix4) -> String {
        m[..3]
            .iter()
            .flatten()
            .map(|v| format!("{v:e}"))
            .collect::<Vec<_>>()
            .join(" ")
    }

    /// A sequence driving along x at 1 m per frame, turning slowly; `Tr` a fixed rigid map.
    fn fake_sequence(dir: &Path, seq: u32, frames: usize) -> (Vec<Matrix4>, Matrix4) {
        let tr = axis_angle([0.3, -1.0, 0.2], 1.4, [0.27, -0.08, -0.06]);
        let poses: Vec<Matrix4> = (0..frames)
            .map(|k| {
                axis_angle(
                    [0.0, 1.0, 0.0],
                    0.01 * k as f64,
                    [k as f64, 0.0, 0.1 * k as f64],
                )
            })
            .collect();
        std::fs::create_dir_all(dir.join("poses")).unwrap();
        let sd = seq_dir(dir, seq);
        std::fs::create_dir_all(sd.join("velodyne")).unwrap();
        let text: String = poses.iter().map(|p| write_row(p) + "\n").collect();
        std::fs::write(dir.join("poses").join(format!("{seq:02}.txt")), text).unwrap();
        std::fs::write(
            sd.join("calib.txt"),
            format!("P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: {}\n", write_row(&tr)),
        )
        .unwrap();
        (poses, tr)
    }

    #[test]
    fn pairs_from_poses_are_chained_and_ten_metres_apart() {
        let dir = tempfile::tempdir().unwrap();
        let (poses, tr) = fake_sequence(dir.path(), 8, 40);
        let pairs = pairs(dir.path(), Split::Test).unwrap();
        // Position of frame k is (k, 0, 0.1k) in camera coordinates and the lever arm is
        // rotated by the slowly turning pose: the first frame ≥ 10 m from frame 0 is frame 10
        // (‖(10, 0, 1)‖ ≈ 10.05 ≥ 10 while frame 9 is at ≈ 9.05).
        let ids: Vec<&str> = pairs.iter().map(|p| p.id.as_str()).collect();
        assert_eq!(ids[0], "08/000010_000000");
        assert_eq!(ids[1], "08/000021_000011");
        assert_eq!(pairs.len(), 3, "{ids:?}");
        for p in &pairs {
            let (_, r, s) = frames(p).unwrap();
            assert!(r > s);
            // Independent ground truth: a source velodyne point through the source scanner
            // pose into the world, back through the reference's.
            let x = [1.0, -2.0, 0.5];
            let world = geometry::apply(&poses[s as usize], geometry::apply(&tr, x));
            let cam_ref = geometry::apply(&geometry::inverse(&poses[r as usize]), world);
            let want = geometry::apply(&geometry::inverse(&tr), cam_ref);
            let got = geometry::apply(&p.transform, x);
            for a in 0..3 {
                assert!((got[a] - want[a]).abs() < 1e-9);
            }
            let t = p.transform;
            assert!((t[0][3].powi(2) + t[1][3].powi(2) + t[2][3].powi(2)).sqrt() >= 10.0);
        }
        assert_eq!(pairs[0].ref_path, "sequences/08/velodyne/000010.bin");
        assert!(matches!(
            super::pairs(dir.path(), Split::Train),
            Err(DatasetError::Layout { .. })
        ));
    }

    #[test]
    fn pair_list_overrides_selection() {
        let dir = tempfile::tempdir().unwrap();
        let (_, _) = fake_sequence(dir.path(), 9, 30);
        std::fs::create_dir_all(dir.path().join("metadata")).unwrap();
        let t = axis_angle([0.0, 0.0, 1.0], 0.2, [9.0, 1.0, 0.0]);
        std::fs::write(
            dir.path().join("metadata/test.txt"),
            format!(
                "# seq frame0 frame1 transform\n9 12 3 {}\n9 20 13\n",
                write_row(&t)
            ),
        )
        .unwrap();
        let pairs = pairs(dir.path(), Split::Test).unwrap();
        assert_eq!(pairs.len(), 2);
        assert_eq!(pairs[0].id, "09/000012_000003");
        assert_eq!(pairs[0].transform, t);
        assert_eq!(frames(&pairs[1]), Some((9, 20, 13)));
        std::fs::write(dir.path().join("metadata/test.txt"), "2 12 3\n").unwrap();
        let e = super::pairs(dir.path(), Split::Test)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("test.txt") && e.contains("not in the test split"),
            "{e}"
        );
        std::fs::write(dir.path().join("metadata/test.txt"), "9 12\n").unwrap();
        let e = super::pairs(dir.path(), Split::Test)
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 1"), "{e}");
    }
}

#[cfg(test)]
mod load_tests {
    use super::tests_support::*;
    use crate::dataset::{Dataset, OpenOptions, Source, Split, voxel_downsample};

    #[test]
    fn scans_are_voxel_downsampled_on_load() {
        let dir = tempfile::tempdir().unwrap();
        let frames = 12;
        sequence_with_scans(dir.path(), 0, frames);
        let opts = OpenOptions {
            split: Split::Train,
            ..OpenOptions::default()
        };
        let ds = Dataset::open_with(dir.path(), &opts).unwrap();
        assert_eq!(ds.setting.as_deref(), Some("kitti"));
        assert_eq!(
            ds.source,
            Source::Kitti {
                split: Split::Train,
                voxel: 0.3
            }
        );
        assert!(!ds.is_empty());
        let pair = ds.load(0).unwrap();
        let raw = crate::cloud::read_cloud(&dir.path().join(&ds.pairs[0].ref_path))
            .unwrap()
            .points;
        assert_eq!(raw.len(), SCAN_POINTS);
        assert_eq!(pair.ref_points, voxel_downsample(&raw, 0.3));
        assert!(pair.ref_points.len() < raw.len() / 2);
        // The test split has no sequence here.
        let e = Dataset::open(dir.path()).unwrap_err().to_string();
        assert!(e.contains("08, 09, 10"), "{e}");
    }
}

#[cfg(test)]
mod tests_support {
    use std::path::Path;

    use crate::geometry::axis_angle;

    /// Points per fake scan.
    pub const SCAN_POINTS: usize = 4000;

    /// A sequence of `frames` frames 1.5 m apart along x, each with a raw `.bin` scan of
    /// uniform points in a 4 × 4 × 1 m box.
    pub fn sequence_with_scans(dir: &Path, seq: u32, frames: usize) {
        let sd = dir.join("sequences").join(format!("{seq:02}"));
        std::fs::create_dir_all(sd.join("velodyne")).unwrap();
        std::fs::create_dir_all(dir.join("poses")).unwrap();
        let mut poses = String::new();
        for k in 0..frames {
            let p = axis_angle([0.0, 1.0, 0.0], 0.0, [1.5 * k as f64, 0.0, 0.0]);
            let row: Vec<String> = p[..3].iter().flatten().map(|v| format!("{v:e}")).collect();
            poses.push_str(&(row.join(" ") + "\n"));
            let mut r = crate::blob::SplitMix64(k as u64);
            let mut bytes = Vec::new();
            for _ in 0..SCAN_POINTS {
                for v in [
                    r.next_f32() * 2.0,
                    r.next_f32() * 2.0,
                    r.next_f32() * 0.5,
                    0.5,
                ] {
                    bytes.extend_from_slice(&v.to_le_bytes());
                }
            }
            std::fs::write(sd.join("velodyne").join(format!("{k:06}.bin")), bytes).unwrap();
        }
        std::fs::write(dir.join("poses").join(format!("{seq:02}.txt")), poses).unwrap();
        std::fs::write(sd.join("calib.txt"), "Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n").unwrap();
    }
}
