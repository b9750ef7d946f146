//! The evaluation report, shared by `speal eval` and `speal baseline`:
//!
//! ```json
//! {"summary": {"pairs", "rr", "rre_deg", "rte_m", "ir", "time_s"},
//!  "pairs": [{"id", "success", "rre_deg", "rte_m", "ir", "inliers", "time_s"}]}
//! ```
//!
//! A pair that could not be read or registered keeps its row with `"error"` and counts as a
//! failure; its measurements are `null`. Summary means, as the paper reports them (facts
//! §6.6): `rre_deg` and `rte_m` over the successful pairs only, `ir` over the pairs that have
//! an inlier ratio, `time_s` over the pairs that ran; `rr` over all pairs.

use serde::{Deserialize, Serialize};

use crate::dataset::Thresholds;
use crate::geometry::{self, Matrix4};

/// One pair's row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairReport {
    /// The pair's id.
    pub id: String,
    /// RRE and RTE both below the thresholds.
    pub success: bool,
    /// Rotation error, degrees.
    pub rre_deg: Option<f64>,
    /// Translation error, metres.
    pub rte_m: Option<f64>,
    /// Inlier ratio of the correspondences under the ground truth.
    pub ir: Option<f64>,
    /// Inliers of the estimate (the method's own count).
    pub inliers: Option<u32>,
    /// Time of the registration, seconds.
    pub time_s: Option<f64>,
    /// Why the pair failed before it produced a transform.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

impl PairReport {
    /// The row of a pair registered to `estimate` against `gt`.
    pub fn registered(
        id: &str,
        estimate: &Matrix4,
        gt: &Matrix4,
        thresholds: Thresholds,
        ir: Option<f64>,
        inliers: u32,
        time_s: f64,
    ) -> Self {
        let rre = geometry::rre_deg(estimate, gt);
        let rte = geometry::rte_m(estimate, gt);
        PairReport {
            id: id.into(),
            success: rre < thresholds.rre_deg && rte < thresholds.rte_m,
            rre_deg: Some(rre),
            rte_m: Some(rte),
            ir,
            inliers: Some(inliers),
            time_s: Some(time_s),
            error: None,
        }
    }

    /// The row of a pair that failed with `error` (unreadable, or refused by the method).
    pub fn failed(id: &str, error: String, time_s: Option<f64>) -> Self {
        PairReport {
            id: id.into(),
            success: false,
            rre_deg: None,
            rte_m: None,
            ir: None,
            inliers: None,
            time_s,
            error: Some(error),
        }
    }
}

/// The summary over all pairs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Number of pairs.
    pub pairs: usize,
    /// Registration recall: successful pairs / all pairs.
    pub rr: f64,
    /// Mean RRE over successful pairs (`null` when none succeeded).
    pub rre_deg: Option<f64>,
    /// Mean RTE over successful pairs.
    pub rte_m: Option<f64>,
    /// Mean inlier ratio over the pairs that have one.
    pub ir: Option<f64>,
    /// Mean time per pair over the pairs that ran.
    pub time_s: Option<f64>,
}

/// A whole report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// The summary.
    pub summary: Summary,
    /// One row per pair, in dataset order.
    pub pairs: Vec<PairReport>,
}

fn mean(values: impl Iterator<Item = f64>) -> Option<f64> {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    (n > 0).then(|| sum / n as f64)
}

impl Summary {
    /// The summary of `rows`.
    pub fn of(rows: &[PairReport]) -> Self {
        let ok = || rows.iter().filter(|r| r.success);
        Summary {
            pairs: rows.len(),
            rr: if rows.is_empty() {
                0.0
            } else {
                ok().count() as f64 / rows.len() as f64
            },
            rre_deg: mean(ok().filter_map(|r| r.rre_deg)),
            rte_m: mean(ok().filter_map(|r| r.rte_m)),
            ir: mean(rows.iter().filter_map(|r| r.ir)),
            time_s: mean(rows.iter().filter_map(|r| r.time_s)),
        }
    }
}

impl Report {
    /// The report of `rows` with its summary.
    pub fn new(rows: Vec<PairReport>) -> Self {
        Report {
            summary: Summary::of(&rows),
            pairs: rows,
        }
    }

    /// Pretty JSON with a trailing newline.
    pub fn to_json(&self) -> String {
        let mut s = serde_json::to_string_pretty(self).unwrap_or_default();
        s.push('\n');
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{IDENTITY, axis_angle, compose};

    #[test]
    fn summary_means_follow_the_paper() {
        let th = Thresholds::default();
        let gt = axis_angle([0.0, 1.0, 0.0], 0.5, [1.0, 0.0, 0.0]);
        let small = compose(
            &axis_angle([0.0, 0.0, 1.0], 1f64.to_radians(), [0.0; 3]),
            &gt,
        );
        let mut far = gt;
        far[1][3] += 3.0;
        let rows = vec![
            PairReport::registered("a", &gt, &gt, th, Some(0.5), 10, 1.0),
            PairReport::registered("b", &small, &gt, th, Some(0.3), 8, 2.0),
            PairReport::registered("c", &far, &gt, th, None, 2, 3.0),
            PairReport::failed("d", "d_ref.npy: cannot read".into(), None),
        ];
        assert!(rows[0].success && rows[1].success && !rows[2].success && !rows[3].success);
        let r = Report::new(rows);
        assert_eq!(r.summary.pairs, 4);
        assert_eq!(r.summary.rr, 0.5);
        assert!((r.summary.rre_deg.unwrap() - 0.5).abs() < 1e-9);
        // The 1° rotation about the origin also moves the translation (1, 0, 0) by 2·sin(0.5°).
        let moved = 2.0 * 0.5f64.to_radians().sin();
        assert!((r.summary.rte_m.unwrap() - moved / 2.0).abs() < 1e-12);
        assert!((r.summary.ir.unwrap() - 0.4).abs() < 1e-12);
        assert_eq!(r.summary.time_s, Some(2.0));
        let v: serde_json::Value = serde_json::from_str(&r.to_json()).unwrap();
        for key in ["pairs", "rr", "rre_deg", "rte_m", "ir", "time_s"] {
            assert!(v["summary"].get(key).is_some(), "{key}");
        }
        assert_eq!(v["pairs"][3]["rre_deg"], serde_json::Value::Null);
        assert!(v["pairs"][3]["error"].is_string());
        assert!(v["pairs"][0].get("error").is_none());
        let none = Report::new(vec![PairReport::registered(
            "x", &IDENTITY, &gt, th, None, 0, 1.0,
        )]);
        assert_eq!(none.summary.rre_deg, None);
    }
}
