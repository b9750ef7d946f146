//! `speal eval`: run the core engine over a dataset and report RRE, RTE, RR, IR, inliers and
//! time per pair and in summary (facts §6.6), as a table on stdout and optionally as the JSON
//! report of `speal_exporter::eval::report`.

use std::path::Path;

use indicatif::{ProgressBar, ProgressStyle};
use speal_core::Model;
use speal_exporter::blob::AlignedBytes;
use speal_exporter::dataset::{Dataset, Thresholds};
use speal_exporter::eval::run::{self, Engine, EvalOptions};

/// What the command was asked to do.
#[derive(Debug)]
pub struct Request<'a> {
    /// Model blob.
    pub model: &'a Path,
    /// Dataset folder.
    pub dataset: &'a Path,
    /// JSON report output.
    pub json: Option<&'a Path>,
    /// Evaluate only the first N pairs.
    pub limit: Option<usize>,
    /// RRE threshold override, degrees.
    pub rre_deg: Option<f64>,
    /// RTE threshold override, metres.
    pub rte_m: Option<f64>,
    /// Superpoints per cloud above which a pair is refused (`None`: no limit).
    pub max_superpoints: Option<u32>,
    /// Heading hypotheses (`speal_core::heading`; 1: the source as given).
    pub headings: u32,
}

/// A failure: the message on stderr, exit code 1.
#[derive(Debug)]
pub struct Failure(pub String);

/// Runs the command.
pub fn run(req: &Request<'_>) -> Result<(), Failure> {
    let mp = req.model.display();
    let blob = AlignedBytes::read(req.model)
        .map_err(|e| Failure(format!("{mp}: cannot read file: {e}")))?;
    let model = Model::open(blob.as_slice()).map_err(|e| Failure(format!("{mp}: {e}")))?;
    let dataset = Dataset::open(req.dataset).map_err(|e| Failure(e.to_string()))?;
    let thresholds = Thresholds {
        rre_deg: req.rre_deg.unwrap_or(dataset.thresholds.rre_deg),
        rte_m: req.rte_m.unwrap_or(dataset.thresholds.rte_m),
    };
    for (name, v) in [("--rre", thresholds.rre_deg), ("--rte", thresholds.rte_m)] {
        if !(v.is_finite() && v > 0.0) {
            return Err(Failure(format!(
                "{name} {v}: a threshold must be finite and positive"
            )));
        }
    }
    let opts = EvalOptions {
        thresholds,
        acceptance_radius: f64::from(model.config().training.eval_acceptance_radius),
        limit: req.limit,
    };
    let n = req.limit.map_or(dataset.len(), |l| l.min(dataset.len()));
    println!(
        "speal eval: {} on {} ({}, {n} of {} pairs; success RRE < {}°, RTE < {} m; IR radius {} m)",
        mp,
        req.dataset.display(),
        dataset.setting.as_deref().unwrap_or("unnamed setting"),
        dataset.len(),
        thresholds.rre_deg,
        thresholds.rte_m,
        opts.acceptance_radius
    );

    let bar = ProgressBar::new(n as u64);
    if let Ok(style) = ProgressStyle::with_template(
        "{bar:40} {pos}/{len} pairs, {elapsed_precise} elapsed, ETA {eta_precise}, {msg}",
    ) {
        bar.set_style(style);
    }
    let mut engine = Engine::new(model)
        .with_max_superpoints(req.max_superpoints)
        .with_headings(req.headings);
    let report = run::evaluate(&dataset, &mut engine, &opts, |rows| {
        let ok = rows.iter().filter(|r| r.success).count();
        bar.set_message(format!("RR {:.1} %", 100.0 * ok as f64 / rows.len() as f64));
        bar.inc(1);
    });
    bar.finish_and_clear();

    print!("{}", run::summary_table(&report, thresholds));
    if let Some(path) = req.json {
        std::fs::write(path, report.to_json())
            .map_err(|e| Failure(format!("{}: cannot write file: {e}", path.display())))?;
        println!("report: {}", path.display());
    }
    Ok(())
}
