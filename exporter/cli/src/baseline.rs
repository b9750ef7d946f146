//! `speal baseline`: the classical FPFH + RANSAC (+ ICP) baseline
//! ([`speal_exporter::baseline`]) on a dataset, reported in the evaluation JSON schema
//! ([`speal_exporter::eval::report`]).

use std::path::Path;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use speal_exporter::baseline::{self, Params};
use speal_exporter::dataset::Dataset;
use speal_exporter::eval::{PairReport, Report};

/// What the command was asked to do.
pub struct Request<'a> {
    /// Dataset folder.
    pub dataset: &'a Path,
    /// JSON report output.
    pub json: Option<&'a Path>,
    /// Run ICP after RANSAC.
    pub icp: bool,
    /// Voxel size (default: from the dataset's setting).
    pub voxel: Option<f32>,
    /// Only the first N pairs.
    pub limit: Option<usize>,
    /// RANSAC seed.
    pub seed: u64,
    /// RANSAC's sample cap.
    pub max_iterations: u32,
    /// Inlier-ratio radius (default 2 × voxel).
    pub ir_radius: Option<f64>,
}

/// Runs the baseline; the error message names the file and the reason.
pub fn run(req: &Request) -> Result<Report, String> {
    let ds = Dataset::open(req.dataset).map_err(|e| e.to_string())?;
    let voxel = req
        .voxel
        .unwrap_or_else(|| baseline::default_voxel(ds.setting.as_deref()));
    if !(voxel > 0.0 && voxel.is_finite()) {
        return Err(format!("--voxel {voxel}: not a positive length in metres"));
    }
    let ir_radius = req.ir_radius.unwrap_or(2.0 * voxel as f64);
    let mut params = Params::new(voxel);
    params.icp = req.icp;
    params.seed = req.seed;
    params.max_iterations = req.max_iterations;
    let n = req.limit.map_or(ds.len(), |l| l.min(ds.len()));
    let bar = ProgressBar::new(n as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} pairs, {elapsed} (eta {eta}) {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut rows = Vec::with_capacity(n);
    for i in 0..n {
        let id = ds.pairs[i].id.clone();
        bar.set_message(id.clone());
        let row = match ds.load(i) {
            Err(e) => PairReport::failed(&id, e.to_string(), None),
            Ok(pair) => {
                let start = Instant::now();
                let out = baseline::register(&pair.ref_points, &pair.src_points, &params);
                let time = start.elapsed().as_secs_f64();
                match out {
                    Ok(o) => PairReport::registered(
                        &id,
                        &o.transform,
                        &pair.transform,
                        ds.thresholds,
                        o.inlier_ratio(&pair.transform, ir_radius),
                        o.inliers,
                        time,
                    ),
                    Err(e) => PairReport::failed(&id, format!("pair {id}: {e}"), Some(time)),
                }
            }
        };
        rows.push(row);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let report = Report::new(rows);
    if let Some(path) = req.json {
        std::fs::write(path, report.to_json())
            .map_err(|e| format!("{}: cannot write the report: {e}", path.display()))?;
    }
    Ok(report)
}

/// The human summary printed on stdout.
pub fn summary_text(r: &Report) -> String {
    let opt = |v: Option<f64>, unit: &str| v.map_or("-".into(), |v| format!("{v:.3}{unit}"));
    let mut s = String::new();
    for p in &r.pairs {
        s += &format!(
            "{}: {} RRE {} RTE {} IR {} inliers {} time {}{}\n",
            p.id,
            if p.success { "ok" } else { "FAIL" },
            opt(p.rre_deg, "°"),
            opt(p.rte_m, " m"),
            opt(p.ir, ""),
            p.inliers.map_or("-".into(), |v| v.to_string()),
            opt(p.time_s, " s"),
            p.error
                .as_ref()
                .map_or(String::new(), |e| format!(" ({e})")),
        );
    }
    let m = &r.summary;
    s += &format!(
        "pairs {} RR {:.3} RRE {} RTE {} IR {} time {}\n",
        m.pairs,
        m.rr,
        opt(m.rre_deg, "°"),
        opt(m.rte_m, " m"),
        opt(m.ir, ""),
        opt(m.time_s, " s"),
    );
    s
}
