//! Evaluating a registration method over a [`Dataset`] (facts §6.6): per pair RRE (degrees),
//! RTE (metres), success under the thresholds, the inlier ratio IR of the method's dense
//! correspondences, its own inlier count and the time of the registration call; the summary
//! as [`Summary::of`] states it (means of RRE and RTE over the successful pairs).
//!
//! IR is the fraction of the dense correspondences `(x, y)` with `‖x − T_gt y‖ <` the model's
//! `training.eval_acceptance_radius` (KITTI 1 m, 3DMatch 0.1 m); a pair with no
//! correspondences has no IR (`null`, left out of the mean). A pair that cannot be read, or
//! that the method refuses with an error, keeps its row with the error and counts as a
//! failure; the run goes on.
//!
//! The method is a [`Registrar`]; [`Engine`] is the product's own, `speal_core::register`,
//! with one arena reused across pairs and grown when a pair needs more.

use std::time::Instant;

use speal_core::input::Point;
use speal_core::{Model, Options, workspace_bytes};

use super::report::{PairReport, Report};
use crate::dataset::{Dataset, Thresholds};
use crate::geometry::{self, Matrix4};

/// What a method returns for one pair.
#[derive(Debug, Clone, PartialEq)]
pub struct Registered {
    /// The estimate mapping src into ref.
    pub transform: Matrix4,
    /// The method's own inlier count.
    pub inliers: u32,
    /// Dense correspondences `(reference point, source point)`.
    pub correspondences: Vec<(Point, Point)>,
}

/// A registration method: `src` into the frame of `ref_points`, or why not.
pub trait Registrar {
    /// Registers one pair.
    fn register(&mut self, src: &[Point], ref_points: &[Point]) -> Result<Registered, String>;
}

/// The core engine behind [`Registrar`]: the workspace is fitted to each pair
/// ([`crate::capacity::fit`], as `speal register`), in one arena that grows when a pair needs
/// more.
#[derive(Debug)]
pub struct Engine<'m> {
    model: Model<'m>,
    arena: Vec<u64>,
    options: Options,
    max_superpoints: Option<u32>,
    headings: u32,
    turned: Vec<Point>,
}

impl<'m> Engine<'m> {
    /// The engine on an opened model, refusing pairs beyond
    /// [`crate::capacity::DEFAULT_MAX_SUPERPOINTS`].
    pub fn new(model: Model<'m>) -> Self {
        Engine {
            model,
            arena: Vec::new(),
            options: Options::default(),
            max_superpoints: Some(crate::capacity::DEFAULT_MAX_SUPERPOINTS),
            headings: 1,
            turned: Vec::new(),
        }
    }

    /// The same engine with a heading search of `headings` turns (`speal_core::heading`;
    /// 0 or 1: none).
    pub fn with_headings(mut self, headings: u32) -> Self {
        self.headings = headings.max(1);
        self
    }

    /// The same engine with another superpoint limit (`None`: none).
    pub fn with_max_superpoints(mut self, limit: Option<u32>) -> Self {
        self.max_superpoints = limit;
        self
    }

    /// The model.
    pub fn model(&self) -> &Model<'m> {
        &self.model
    }

    /// Bytes of the arena now held.
    pub fn arena_bytes(&self) -> usize {
        self.arena.len() * 8
    }
}

impl Registrar for Engine<'_> {
    fn register(&mut self, src: &[Point], ref_points: &[Point]) -> Result<Registered, String> {
        let config = self.model.config();
        let cap = crate::capacity::fit_headings(
            config,
            src,
            ref_points,
            self.max_superpoints,
            self.headings,
        )
        .map_err(|e| format!("engine: {e}"))?
        .cap;
        let words = workspace_bytes(config, &cap).div_ceil(8);
        if self.arena.len() < words {
            self.arena.resize(words, 0);
        }
        let arena: &mut [u8] = bytemuck::cast_slice_mut(&mut self.arena);
        if self.headings > 1 && self.turned.len() < src.len() {
            self.turned.resize(src.len(), [0.0; 3]);
        }
        let (out, heading) = speal_core::register_headings(
            &self.model,
            &cap,
            arena,
            &mut self.turned,
            src,
            ref_points,
            self.options,
            self.headings,
        )
        .map_err(|e| format!("engine: {e}"))?;
        let c = &out.correspondences;
        // Source points of the turned source, turned back to the input's frame.
        let mut src_points = vec![[0.0f32; 3]; c.src_points.len()];
        speal_core::heading::turn_about_z(c.src_points, -heading.angle, &mut src_points)
            .map_err(|e| format!("engine: {e}"))?;
        Ok(Registered {
            transform: geometry::from_f32(&out.transform),
            inliers: out.inliers,
            correspondences: c.ref_points.iter().copied().zip(src_points).collect(),
        })
    }
}

/// How to evaluate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvalOptions {
    /// Success thresholds (the dataset's unless overridden).
    pub thresholds: Thresholds,
    /// IR radius, metres (the model's `training.eval_acceptance_radius`).
    pub acceptance_radius: f64,
    /// Evaluate only the first `limit` pairs.
    pub limit: Option<usize>,
}

/// The inlier ratio of `correspondences` under `gt` with `radius`; `None` when there are none.
pub fn inlier_ratio(correspondences: &[(Point, Point)], gt: &Matrix4, radius: f64) -> Option<f64> {
    if correspondences.is_empty() {
        return None;
    }
    let inside = correspondences
        .iter()
        .filter(|(r, s)| {
            let m = geometry::apply(gt, s.map(f64::from));
            let d2: f64 = (0..3).map(|i| (f64::from(r[i]) - m[i]).powi(2)).sum();
            d2 < radius * radius
        })
        .count();
    Some(inside as f64 / correspondences.len() as f64)
}

/// Evaluates `registrar` on the pairs of `dataset` in order; `progress` sees every row as it
/// is made, with the rows so far.
pub fn evaluate(
    dataset: &Dataset,
    registrar: &mut impl Registrar,
    opts: &EvalOptions,
    mut progress: impl FnMut(&[PairReport]),
) -> Report {
    let n = opts.limit.map_or(dataset.len(), |l| l.min(dataset.len()));
    let mut rows = Vec::with_capacity(n);
    for i in 0..n {
        let id = dataset.pairs[i].id.clone();
        let row = match dataset.load(i) {
            Err(e) => PairReport::failed(&id, e.to_string(), None),
            Ok(pair) => {
                let t0 = Instant::now();
                let result = registrar.register(&pair.src_points, &pair.ref_points);
                let time_s = t0.elapsed().as_secs_f64();
                match result {
                    Err(e) => PairReport::failed(&id, e, Some(time_s)),
                    Ok(r) => PairReport::registered(
                        &id,
                        &r.transform,
                        &pair.transform,
                        opts.thresholds,
                        inlier_ratio(&r.correspondences, &pair.transform, opts.acceptance_radius),
                        r.inliers,
                        time_s,
                    ),
                }
            }
        };
        rows.push(row);
        progress(&rows);
    }
    Report::new(rows)
}

/// The report as a plain-text table: the summary, then the failed pairs' errors.
pub fn summary_table(report: &Report, thresholds: Thresholds) -> String {
    let s = &report.summary;
    let opt = |v: Option<f64>, scale: f64, unit: &str| {
        v.map_or("-".to_string(), |v| format!("{:.4}{unit}", v * scale))
    };
    let ok = report.pairs.iter().filter(|r| r.success).count();
    let errors: Vec<&PairReport> = report.pairs.iter().filter(|r| r.error.is_some()).collect();
    let mut out = String::new();
    let mut line = |k: &str, v: String| out.push_str(&format!("  {k:<26} {v}\n"));
    line("pairs", s.pairs.to_string());
    line(
        "RR",
        format!(
            "{:.2} % ({ok}/{}; RRE < {}°, RTE < {} m)",
            100.0 * s.rr,
            s.pairs,
            thresholds.rre_deg,
            thresholds.rte_m
        ),
    );
    line("RRE (successful, mean)", opt(s.rre_deg, 1.0, " deg"));
    line("RTE (successful, mean)", opt(s.rte_m, 1.0, " m"));
    line("IR (mean)", opt(s.ir.map(|v| 100.0 * v), 1.0, " %"));
    line("time per pair (mean)", opt(s.time_s, 1.0, " s"));
    line("failed with an error", errors.len().to_string());
    for r in errors.iter().take(10) {
        out.push_str(&format!(
            "    {}: {}\n",
            r.id,
            r.error.as_deref().unwrap_or_default()
        ));
    }
    if errors.len() > 10 {
        out.push_str(&format!(
            "    … {} more in the JSON report\n",
            errors.len() - 10
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{Manifest, PairEntry};
    use crate::geometry::{axis_angle, compose};
    use std::collections::VecDeque;

    /// Answers with prepared results in call order, and records the clouds it was given.
    struct Fake {
        answers: VecDeque<Result<Registered, String>>,
        seen: Vec<(usize, usize)>,
    }

    impl Registrar for Fake {
        fn register(&mut self, src: &[Point], r: &[Point]) -> Result<Registered, String> {
            self.seen.push((src.len(), r.len()));
            self.answers.pop_front().expect("one answer per pair")
        }
    }

    fn cloud(n: usize, seed: u64) -> Vec<Point> {
        let mut r = crate::blob::SplitMix64(seed);
        (0..n)
            .map(|_| [0, 1, 2].map(|_| r.next_f32() * 5.0))
            .collect()
    }

    fn write_npy(path: &std::path::Path, pts: &[Point]) {
        crate::cloud::npy::write_points(path, pts).unwrap();
    }

    #[test]
    fn known_errors_give_exact_metrics() {
        let dir = tempfile::tempdir().unwrap();
        let gts = [
            axis_angle([0.0, 0.0, 1.0], 0.4, [2.0, -1.0, 0.5]),
            axis_angle([1.0, 1.0, 0.0], -0.9, [0.0, 3.0, 1.0]),
            axis_angle([0.0, 1.0, 0.0], 0.1, [0.0, 0.0, 0.0]),
            axis_angle([0.3, 0.0, 1.0], 1.2, [1.0, 1.0, 1.0]),
            axis_angle([0.0, 0.0, 1.0], 0.0, [0.0, 0.0, 0.0]),
        ];
        let mut m = Manifest::new(Some("kitti"), Thresholds::default());
        for (i, gt) in gts.iter().enumerate() {
            let (rp, sp) = (format!("{i}_ref.npy"), format!("{i}_src.npy"));
            // Pair 3's source is never written: unreadable.
            write_npy(&dir.path().join(&rp), &cloud(40 + i, i as u64));
            if i != 3 {
                write_npy(&dir.path().join(&sp), &cloud(30 + i, 10 + i as u64));
            }
            m.pairs.push(PairEntry {
                id: format!("p{i}"),
                ref_path: rp,
                src_path: sp,
                transform: *gt,
                extra: Default::default(),
            });
        }
        m.write(dir.path()).unwrap();
        let ds = Dataset::open(dir.path()).unwrap();

        // Pair 0: 3° about x off the truth, translation off by (0, 0.3, 0.4) → RTE 0.5 m.
        let mut est0 = compose(
            &axis_angle([1.0, 0.0, 0.0], 3f64.to_radians(), [0.0; 3]),
            &gts[0],
        );
        est0[0][3] = gts[0][0][3];
        est0[1][3] = gts[0][1][3] + 0.3;
        est0[2][3] = gts[0][2][3] + 0.4;
        // Its correspondences: 4 exact under the truth, 1 at 0.9 m, 1 at 1.1 m (radius 1 m):
        // IR = 5/6.
        let src: Vec<Point> = cloud(6, 77);
        let corr0: Vec<(Point, Point)> = src
            .iter()
            .enumerate()
            .map(|(k, s)| {
                let mut r = geometry::apply(&gts[0], s.map(f64::from));
                r[1] += [0.0, 0.0, 0.0, 0.0, 0.9, 1.1][k];
                (r.map(|v| v as f32), *s)
            })
            .collect();
        // Pair 1: 7° off: a failure at 5°, with RTE 1 m.
        let mut est1 = compose(
            &axis_angle([0.0, 1.0, 0.0], 7f64.to_radians(), [0.0; 3]),
            &gts[1],
        );
        est1[0][3] = gts[1][0][3] + 1.0;
        est1[1][3] = gts[1][1][3];
        est1[2][3] = gts[1][2][3];
        // Pair 2: exact, no correspondences (no IR). Pair 4: refused by the method.
        let answers = VecDeque::from([
            Ok(Registered {
                transform: est0,
                inliers: 17,
                correspondences: corr0,
            }),
            Ok(Registered {
                transform: est1,
                inliers: 3,
                correspondences: vec![([0.0; 3], [50.0; 3])],
            }),
            Ok(Registered {
                transform: gts[2],
                inliers: 9,
                correspondences: vec![],
            }),
            Err("engine: too few points".into()),
        ]);
        let mut fake = Fake {
            answers,
            seen: vec![],
        };
        let opts = EvalOptions {
            thresholds: ds.thresholds,
            acceptance_radius: 1.0,
            limit: None,
        };
        let mut calls = 0;
        let rep = evaluate(&ds, &mut fake, &opts, |rows| {
            calls += 1;
            assert_eq!(rows.len(), calls);
        });
        assert_eq!(calls, 5);
        // The unreadable pair never reached the method; the others came as (src, ref).
        assert_eq!(fake.seen, vec![(30, 40), (31, 41), (32, 42), (34, 44)]);
        let p = &rep.pairs;
        let close = |a: Option<f64>, b: f64| (a.unwrap() - b).abs() < 1e-9;
        assert!(p[0].success && close(p[0].rre_deg, 3.0) && close(p[0].rte_m, 0.5));
        assert!(close(p[0].ir, 5.0 / 6.0));
        assert_eq!(p[0].inliers, Some(17));
        assert!(!p[1].success && close(p[1].rre_deg, 7.0) && close(p[1].rte_m, 1.0));
        assert!(close(p[1].ir, 0.0));
        assert!(p[2].success && p[2].rre_deg.unwrap() < 1e-5 && close(p[2].rte_m, 0.0));
        assert_eq!(p[2].ir, None);
        assert!(!p[3].success && p[3].time_s.is_none());
        let e3 = p[3].error.as_deref().unwrap();
        assert!(e3.contains("p3") && e3.contains("3_src.npy"), "{e3}");
        assert!(!p[4].success && p[4].time_s.is_some());
        assert_eq!(p[4].error.as_deref(), Some("engine: too few points"));
        let s = &rep.summary;
        assert_eq!(s.pairs, 5);
        assert!((s.rr - 0.4).abs() < 1e-12);
        // Means over the two successful pairs: (3 + ~0) / 2 and (0.5 + 0) / 2.
        assert!((s.rre_deg.unwrap() - (3.0 + p[2].rre_deg.unwrap()) / 2.0).abs() < 1e-12);
        assert!((s.rre_deg.unwrap() - 1.5).abs() < 1e-5);
        assert!((s.rte_m.unwrap() - 0.25).abs() < 1e-9);
        assert!((s.ir.unwrap() - (5.0 / 6.0) / 2.0).abs() < 1e-12);
        // Overridden thresholds: at 10° pair 1 succeeds too.
        let mut fake2 = Fake {
            answers: VecDeque::from([
                Ok(Registered {
                    transform: est0,
                    inliers: 1,
                    correspondences: vec![],
                }),
                Ok(Registered {
                    transform: est1,
                    inliers: 1,
                    correspondences: vec![],
                }),
            ]),
            seen: vec![],
        };
        let loose = EvalOptions {
            thresholds: Thresholds {
                rre_deg: 10.0,
                rte_m: 2.0,
            },
            limit: Some(2),
            ..opts
        };
        let rep2 = evaluate(&ds, &mut fake2, &loose, |_| {});
        assert_eq!(rep2.summary.pairs, 2);
        assert_eq!(rep2.summary.rr, 1.0);
        let table = summary_table(&rep, ds.thresholds);
        assert!(
            table.contains("40.00 %") && table.contains("p3:"),
            "{table}"
        );
    }

    #[test]
    fn inlier_ratio_by_hand() {
        let gt = axis_angle(
            [0.0, 0.0, 1.0],
            std::f64::consts::FRAC_PI_2,
            [1.0, 0.0, 0.0],
        );
        // (1, 0, 0) maps to (1, 1, 0).
        let c = [
            ([1.0, 1.0, 0.0], [1.0, 0.0, 0.0]),
            ([1.0, 1.5, 0.0], [1.0, 0.0, 0.0]),
            ([1.0, 2.0, 0.0], [1.0, 0.0, 0.0]),
            ([4.0, 1.0, 0.0], [1.0, 0.0, 0.0]),
        ];
        assert_eq!(inlier_ratio(&c, &gt, 1.0), Some(0.5));
        assert_eq!(inlier_ratio(&c, &gt, 1.01), Some(0.75));
        assert_eq!(inlier_ratio(&[], &gt, 1.0), None);
    }
}
