//! 3DMatch / 3DLoMatch fragments with the benchmark's `gt.log` (facts §1.2, §6.6):
//!
//! ```text
//! DIR/benchmarks/<BENCHMARK>/<scene>/gt.log     BENCHMARK = 3DMatch or 3DLoMatch
//! DIR/fragments_2p5cm/<scene>/cloud_bin_<k>.npy fragments, 2.5 cm voxelised (also .ply)
//! DIR/pairs.json                                optional pair list of this copy
//! ```
//!
//! `gt.log` holds one record of five lines per pair: `i j n`, then the 4×4 matrix, which maps
//! fragment `j` into fragment `i`'s frame. So fragment `i` is the reference, `j` the source, and
//! the matrix is the ground truth as the project states it (`p_ref = R p_src + t`). Pair ids
//! are `<scene>/<i>_<j>`. Every record of the log is a pair; the official registration recall
//! only counts pairs with `j > i + 1` (facts §6.6), which their `consecutive` key (false)
//! marks.
//!
//! `pairs.json`, when present and no benchmark is asked for, lists the pairs instead:
//! `{"pairs": [{"name", "source", "target", "T"}]}` with paths relative to `DIR`, the
//! target as reference and `T` mapping source points into the target frame.
//!
//! Success thresholds: 15° and 0.3 m, the RRE/RTE thresholds used for 3DMatch in the
//! literature (the official recall uses the `gt.info` error instead).

use std::path::{Path, PathBuf};

use serde::Deserialize;
use serde_json::{Map, json};

use super::{DatasetError, PairEntry, Thresholds};
use crate::geometry::{self, Matrix4};

/// Fragment folder below the dataset root.
pub const FRAGMENTS: &str = "fragments_2p5cm";
/// The benchmark read when none is asked for and there is no `pairs.json`.
pub const DEFAULT_BENCHMARK: &str = "3DMatch";
/// RRE / RTE success thresholds of the 3DMatch setting.
pub const THRESHOLDS: Thresholds = Thresholds {
    rre_deg: 15.0,
    rte_m: 0.3,
};

/// Tolerance of the rigidity check of recorded transforms: the benchmark's matrices are
/// stored with nine digits and are off orthonormal by up to ~1e-4 (determinant).
pub const RIGID_TOL: f64 = 1e-3;

/// Whether `dir` looks like this layout (`benchmarks/` beside the fragments).
pub fn detect(dir: &Path) -> bool {
    dir.join("benchmarks").is_dir() && dir.join(FRAGMENTS).is_dir()
}

fn layout(path: &Path, reason: impl Into<String>) -> DatasetError {
    DatasetError::Layout {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// One record of a `gt.log`: fragments `i` (reference), `j` (source), the matrix.
pub fn read_gt_log(path: &Path) -> Result<Vec<(u32, u32, Matrix4)>, DatasetError> {
    let text =
        std::fs::read_to_string(path).map_err(|e| layout(path, format!("cannot read: {e}")))?;
    let lines: Vec<(usize, &str)> = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .collect();
    if !lines.len().is_multiple_of(5) {
        return Err(layout(
            path,
            format!(
                "{} non-empty lines: not records of five lines (`i j n` and a 4×4 matrix)",
                lines.len()
            ),
        ));
    }
    let mut out = Vec::new();
    for rec in lines.chunks(5) {
        let (no, head) = rec[0];
        let ids: Vec<u32> = head
            .split_whitespace()
            .map(|t| t.parse::<u32>())
            .collect::<Result<_, _>>()
            .map_err(|_| layout(path, format!("line {}: `{head}` is not `i j n`", no + 1)))?;
        if ids.len() != 3 {
            return Err(layout(
                path,
                format!("line {}: `{head}` is not `i j n`", no + 1),
            ));
        }
        let mut m = [[0.0; 4]; 4];
        for (row, &(no, l)) in m.iter_mut().zip(&rec[1..]) {
            let v: Vec<f64> = l
                .split_whitespace()
                .map(|t| t.parse::<f64>())
                .collect::<Result<_, _>>()
                .map_err(|_| layout(path, format!("line {}: not four numbers", no + 1)))?;
            if v.len() != 4 {
                return Err(layout(path, format!("line {}: not four numbers", no + 1)));
            }
            row.copy_from_slice(&v);
        }
        if !geometry::is_rigid(&m, RIGID_TOL) {
            return Err(layout(
                path,
                format!("line {}: the matrix is not rigid", no + 2),
            ));
        }
        out.push((ids[0], ids[1], m));
    }
    Ok(out)
}

/// A fragment's path relative to the root: `.npy`, or `.ply` when only that exists.
fn fragment(dir: &Path, scene: &str, k: u32) -> String {
    let base = format!("{FRAGMENTS}/{scene}/cloud_bin_{k}");
    let npy = format!("{base}.npy");
    if dir.join(&npy).is_file() || !dir.join(format!("{base}.ply")).is_file() {
        npy
    } else {
        format!("{base}.ply")
    }
}

/// The pairs of every scene of `benchmark`, scenes in name order, records in log order.
pub fn benchmark_pairs(dir: &Path, benchmark: &str) -> Result<Vec<PairEntry>, DatasetError> {
    let bdir = dir.join("benchmarks").join(benchmark);
    let read = std::fs::read_dir(&bdir).map_err(|e| layout(&bdir, format!("cannot list: {e}")))?;
    let mut scenes: Vec<PathBuf> = read
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("gt.log").is_file())
        .collect();
    scenes.sort();
    if scenes.is_empty() {
        return Err(layout(&bdir, "no <scene>/gt.log"));
    }
    let mut out = Vec::new();
    for s in scenes {
        let scene = s
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or_default()
            .to_string();
        for (i, j, t) in read_gt_log(&s.join("gt.log"))? {
            let mut extra = Map::new();
            extra.insert("scene".into(), json!(scene));
            extra.insert("benchmark".into(), json!(benchmark));
            extra.insert("consecutive".into(), json!(j <= i + 1));
            out.push(PairEntry {
                id: format!("{scene}/{i}_{j}"),
                ref_path: fragment(dir, &scene, i),
                src_path: fragment(dir, &scene, j),
                transform: t,
                extra,
            });
        }
    }
    Ok(out)
}

#[derive(Deserialize)]
struct ListFile {
    pairs: Vec<ListPair>,
}

#[derive(Deserialize)]
struct ListPair {
    name: String,
    source: String,
    target: String,
    #[serde(rename = "T")]
    t: Matrix4,
}

/// The pairs of `DIR/pairs.json` (module docs).
pub fn listed_pairs(dir: &Path) -> Result<Vec<PairEntry>, DatasetError> {
    let path = dir.join("pairs.json");
    let text =
        std::fs::read_to_string(&path).map_err(|e| layout(&path, format!("cannot read: {e}")))?;
    let list: ListFile =
        serde_json::from_str(&text).map_err(|e| layout(&path, format!("not a pair list: {e}")))?;
    list.pairs
        .into_iter()
        .map(|p| {
            if !geometry::is_rigid(&p.t, RIGID_TOL) {
                return Err(layout(&path, format!("pair {:?}: T is not rigid", p.name)));
            }
            Ok(PairEntry {
                id: p.name,
                ref_path: p.target,
                src_path: p.source,
                transform: p.t,
                extra: Map::new(),
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{Dataset, OpenOptions, Pair, Source};

    /// Fraction of (a sample of) src points mapped by `t` within `thr` of their nearest
    /// reference point, by brute force.
    fn inlier_fraction(pair: &Pair, t: &Matrix4, thr: f64) -> f64 {
        let step = (pair.src_points.len() / 1500).max(1);
        let (mut hit, mut n) = (0, 0);
        for s in pair.src_points.iter().step_by(step) {
            let q = geometry::apply(t, s.map(f64::from));
            let near = pair.ref_points.iter().any(|r| {
                (0..3)
                    .map(|i| (f64::from(r[i]) - q[i]).powi(2))
                    .sum::<f64>()
                    < thr * thr
            });
            hit += usize::from(near);
            n += 1;
        }
        hit as f64 / n as f64
    }

    #[test]
    fn shared_pairs_align_under_the_gt_log_transform() {
        let dir = crate::dataset::shared_data("3dmatch");
        let opts = OpenOptions {
            benchmark: Some("3DMatch".into()),
            ..OpenOptions::default()
        };
        let ds = Dataset::open_with(&dir, &opts).unwrap();
        assert_eq!(ds.setting.as_deref(), Some("3dmatch"));
        assert_eq!(
            ds.source,
            Source::ThreeDMatch {
                benchmark: Some("3DMatch".into())
            }
        );
        // Every record of the eight scenes' logs (8115 lines, five per record).
        assert_eq!(ds.len(), 1623);
        let listed = Dataset::open(&dir).unwrap();
        assert_eq!(listed.source, Source::ThreeDMatch { benchmark: None });
        let mut checked = 0;
        for id in [
            "7-scenes-redkitchen/0_5",
            "sun3d-hotel_umd-maryland_hotel3/8_15",
        ] {
            let i = ds.pairs.iter().position(|p| p.id == id).unwrap();
            let pair = ds.load(i).unwrap();
            // The pair list of the copy, written independently, states the same transform for
            // the same fragments (target = reference).
            let same = listed
                .pairs
                .iter()
                .find(|p| p.ref_path == ds.pairs[i].ref_path && p.src_path == ds.pairs[i].src_path)
                .unwrap();
            for (a, b) in same
                .transform
                .iter()
                .flatten()
                .zip(pair.transform.iter().flatten())
            {
                assert!((a - b).abs() < 1e-6);
            }
            let thr = 0.0375;
            let at_gt = inlier_fraction(&pair, &pair.transform, thr);
            let at_id = inlier_fraction(&pair, &geometry::IDENTITY, thr);
            let at_inv = inlier_fraction(&pair, &geometry::inverse(&pair.transform), thr);
            assert!(
                at_gt > 0.3 && at_gt > 3.0 * at_id && at_gt > 3.0 * at_inv,
                "{id}: {at_gt} {at_id} {at_inv}"
            );
            checked += 1;
        }
        assert_eq!(checked, 2);
        // A record whose fragments this copy lacks is an error naming the file.
        let i = ds
            .pairs
            .iter()
            .position(|p| p.id == "7-scenes-redkitchen/0_1")
            .unwrap();
        let e = ds.load(i).unwrap_err().to_string();
        assert!(e.contains("cloud_bin_1.npy"), "{e}");
        // Every listed pair of the copy aligns.
        for i in 0..listed.len() {
            let pair = listed.load(i).unwrap();
            let at_gt = inlier_fraction(&pair, &pair.transform, 0.0375);
            let at_id = inlier_fraction(&pair, &geometry::IDENTITY, 0.0375);
            assert!(
                at_gt > 0.15 && at_gt > 2.0 * at_id,
                "{}: {at_gt} {at_id}",
                pair.id
            );
        }
    }

    #[test]
    fn gt_log_records_and_errors() {
        let dir = tempfile::tempdir().unwrap();
        let scene = dir.path().join("benchmarks/3DLoMatch/scene-a");
        std::fs::create_dir_all(&scene).unwrap();
        std::fs::create_dir_all(dir.path().join(FRAGMENTS).join("scene-a")).unwrap();
        std::fs::write(
            scene.join("gt.log"),
            "0\t2\t5\n1 0 0 0.5\n0 1 0 0\n0 0 1 0\n0 0 0 1\n3 4 5\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",
        )
        .unwrap();
        std::fs::write(
            dir.path().join(FRAGMENTS).join("scene-a/cloud_bin_4.ply"),
            "",
        )
        .unwrap();
        assert!(detect(dir.path()));
        let opts = OpenOptions {
            benchmark: Some("3DLoMatch".into()),
            ..OpenOptions::default()
        };
        let ds = Dataset::open_with(dir.path(), &opts).unwrap();
        assert_eq!(ds.len(), 2);
        assert_eq!(ds.pairs[0].id, "scene-a/0_2");
        assert_eq!(
            ds.pairs[0].ref_path,
            "fragments_2p5cm/scene-a/cloud_bin_0.npy"
        );
        assert_eq!(
            ds.pairs[0].src_path,
            "fragments_2p5cm/scene-a/cloud_bin_2.npy"
        );
        assert_eq!(ds.pairs[0].transform[0][3], 0.5);
        assert_eq!(ds.pairs[0].extra["consecutive"], false);
        assert_eq!(ds.pairs[1].extra["consecutive"], true);
        assert_eq!(
            ds.pairs[1].src_path,
            "fragments_2p5cm/scene-a/cloud_bin_4.ply"
        );
        assert_eq!(ds.thresholds, THRESHOLDS);
        std::fs::write(
            scene.join("gt.log"),
            "0 2 5\n2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",
        )
        .unwrap();
        let e = Dataset::open_with(dir.path(), &opts)
            .unwrap_err()
            .to_string();
        assert!(e.contains("gt.log") && e.contains("not rigid"), "{e}");
        std::fs::write(scene.join("gt.log"), "0 2 5\n1 0 0 0\n").unwrap();
        let e = Dataset::open_with(dir.path(), &opts)
            .unwrap_err()
            .to_string();
        assert!(e.contains("five lines"), "{e}");
    }
}
