//! Neighbour-limit calibration (facts §1.7), with the engine's own pyramid builder.
//!
//! * `hist_n = ⌈(4/3)·π·(r/v + 1)³⌉` (KITTI 607, 3DMatch 180), `r` the stage-0 radius and `v`
//!   the stage-0 voxel.
//! * For each training sample in turn (augmented, with the training point limit: the caller's
//!   iterator, e.g. [`super::augment::training_sample`] over a training split), the pyramid is
//!   built with every limit at `hist_n`; for every level `s` the real neighbour count of every
//!   row of `neighbors[s]` (entries below the padding value) goes into a histogram of bins
//!   `0..hist_n` (a count of `hist_n` falls off it). Calibration stops after the first sample
//!   at which every level's histogram holds more than 2000 counts.
//! * `limit_s` = the number of bins `b` with `cumsum_s[b] < 0.8 · total_s`: the smallest count
//!   whose cumulative fraction reaches 80 %.

use speal_core::ModelConfig;
use speal_core::input::Point;
use speal_core::workspace::{Capacity, Carver};

use super::augment::{Augmentation, point_limit};
use super::{Dataset, Pair};

/// The seed of the official calibration runs (facts §1.7).
pub const SEED: u64 = 7351;

/// Fraction of the neighbour counts a limit keeps.
pub const KEEP_RATIO: f64 = 0.8;
/// Counts every level's histogram must exceed before calibration stops.
pub const SAMPLE_THRESHOLD: u64 = 2000;

/// `⌈(4/3)·π·(r/v + 1)³⌉` of `config`'s stage-0 radius and voxel.
pub fn hist_n(config: &ModelConfig) -> usize {
    let b = &config.backbone;
    let ratio = f64::from(b.init_radius) / f64::from(b.init_voxel_size) + 1.0;
    (4.0 / 3.0 * std::f64::consts::PI * ratio.powi(3)).ceil() as usize
}

/// The limit of one level's histogram: bins whose cumulative count is below
/// `KEEP_RATIO · total`.
pub fn limit_of(hist: &[u64]) -> usize {
    let total: u64 = hist.iter().sum();
    let bound = KEEP_RATIO * total as f64;
    let mut cum = 0u64;
    hist.iter()
        .filter(|&&h| {
            cum += h;
            (cum as f64) < bound
        })
        .count()
}

/// The result of [`calibrate`].
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// One limit per stage, for `ModelConfig.backbone.neighbor_limits`.
    pub limits: Vec<u16>,
    /// Histograms per level (`hist_n` bins each).
    pub histograms: Vec<Vec<u64>>,
    /// Samples used.
    pub samples: usize,
    /// Whether every level passed [`SAMPLE_THRESHOLD`] (false: the samples ran out first).
    pub reached_threshold: bool,
}

impl Calibration {
    /// `config` with these limits.
    pub fn apply(&self, mut config: ModelConfig) -> ModelConfig {
        for (s, &l) in self.limits.iter().enumerate() {
            config.backbone.neighbor_limits[s] = l;
        }
        config
    }
}

/// Why calibration failed.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    /// A sample could not be produced (the caller's error, as text).
    #[error("calibration sample {index}: {message}")]
    Sample {
        /// The sample's index.
        index: usize,
        /// What went wrong.
        message: String,
    },
    /// The engine's pyramid builder refused a sample.
    #[error("calibration sample {index} ({id}): pyramid: {source}")]
    Pyramid {
        /// The sample's index.
        index: usize,
        /// The pair's id.
        id: String,
        /// The engine's error.
        source: speal_core::Error,
    },
    /// No sample at all.
    #[error("calibration needs at least one training sample")]
    NoSamples,
}

/// Neighbour counts per level of one pair's pyramid built with every limit at `hist_n`.
pub fn neighbour_counts(
    config: &ModelConfig,
    ref_points: &[Point],
    src_points: &[Point],
) -> Result<Vec<Vec<usize>>, speal_core::Error> {
    let mut cfg = *config;
    let n = hist_n(config).min(usize::from(u16::MAX)) as u16;
    for s in 0..cfg.num_stages() {
        cfg.backbone.neighbor_limits[s] = n;
    }
    let cap = Capacity::for_points(ref_points.len().max(src_points.len()).max(1) as u32);
    let bytes = speal_core::pyramid::build::bytes(&cfg, &cap);
    let mut arena = vec![0u64; bytes.div_ceil(8) + 1];
    let mut carver = Carver::new(bytemuck::cast_slice_mut(&mut arena))?;
    let pyramid = speal_core::pyramid::build(&cfg, &cap, &mut carver, ref_points, src_points)?;
    Ok(pyramid
        .neighbors
        .iter()
        .map(|t| {
            (0..t.rows())
                .map(|i| t.row(i).iter().filter(|&j| j < t.pad).count())
                .collect()
        })
        .collect())
}

/// Calibrates the neighbour limits of `config` on `samples` (module docs).
pub fn calibrate<E: std::fmt::Display>(
    config: &ModelConfig,
    samples: impl IntoIterator<Item = Result<Pair, E>>,
) -> Result<Calibration, CalibrationError> {
    let bins = hist_n(config);
    let l = config.num_stages();
    let mut hists = vec![vec![0u64; bins]; l];
    let mut used = 0;
    let mut reached = false;
    for (index, sample) in samples.into_iter().enumerate() {
        let pair = sample.map_err(|e| CalibrationError::Sample {
            index,
            message: e.to_string(),
        })?;
        let counts =
            neighbour_counts(config, &pair.ref_points, &pair.src_points).map_err(|source| {
                CalibrationError::Pyramid {
                    index,
                    id: pair.id.clone(),
                    source,
                }
            })?;
        for (h, level) in hists.iter_mut().zip(&counts) {
            for &c in level {
                if c < bins {
                    h[c] += 1;
                }
            }
        }
        used += 1;
        if hists
            .iter()
            .all(|h| h.iter().sum::<u64>() > SAMPLE_THRESHOLD)
        {
            reached = true;
            break;
        }
    }
    if used == 0 {
        return Err(CalibrationError::NoSamples);
    }
    Ok(Calibration {
        limits: hists.iter().map(|h| limit_of(h) as u16).collect(),
        histograms: hists,
        samples: used,
        reached_threshold: reached,
    })
}

/// [`calibrate`] on the training samples of `dataset` in order: each pair loaded, cut to
/// `limit` points, then augmented with `augmentation` (facts §1.2, §6.5; `None`: as stored),
/// from one ChaCha8 generator seeded with `seed` (e.g. [`SEED`]).
pub fn calibrate_dataset(
    config: &ModelConfig,
    dataset: &Dataset,
    augmentation: Option<&Augmentation>,
    limit: usize,
    seed: u64,
) -> Result<Calibration, CalibrationError> {
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let samples = (0..dataset.len()).map(|i| {
        dataset.load(i).map(|pair| {
            let cut = point_limit(&pair, limit, &mut rng);
            match augmentation {
                Some(aug) => super::augment::augment(&cut, aug, &mut rng).0,
                None => cut,
            }
        })
    });
    calibrate(config, samples)
}

#[cfg(test)]
mod tests {
    use super::*;
    use speal_core::Preset;

    #[test]
    fn hist_n_of_the_presets() {
        assert_eq!(hist_n(&Preset::GeoTransformerKitti.config()), 607);
        assert_eq!(hist_n(&Preset::GeoTransformer3DMatch.config()), 180);
    }

    #[test]
    fn quantile_rule_on_a_hand_computed_histogram() {
        // Counts 0..5 with frequencies 1, 2, 3, 4, 0, 10: total 20, bound 16; cumulative sums
        // 1, 3, 6, 10, 10, 20: five bins lie below 16, so the limit is 5 (count 5 is the
        // smallest whose cumulative fraction reaches 80 %).
        assert_eq!(limit_of(&[1, 2, 3, 4, 0, 10]), 5);
        // Cumulative exactly at the bound is not below it: 8 of 10 at count 1 → limit 1.
        assert_eq!(limit_of(&[2, 6, 2]), 1);
        // All at zero.
        assert_eq!(limit_of(&[5, 0, 0]), 0);
        assert_eq!(limit_of(&[0, 0, 0]), 0);
    }

    /// Reads one of the shared bench clouds, `N×3` float32.
    fn bench(name: &str) -> Option<Vec<Point>> {
        let path = super::super::shared_data(&format!("bench/{name}"));
        Some(crate::cloud::read_cloud(&path).unwrap().points)
    }

    #[test]
    fn counts_match_a_brute_force_radius_search() {
        let Some(r) = bench("ref.npy") else { return };
        let Some(s) = bench("src.npy") else { return };
        let config = Preset::GeoTransformerKitti.config();
        let counts = neighbour_counts(&config, &r, &s).unwrap();
        assert_eq!(counts.len(), 5);
        assert_eq!(counts[0].len(), r.len() + s.len());
        // Level 0 is the stacked input: brute-force count (d² < r², same cloud, limit 607) on
        // a few rows of each cloud.
        let rad = config.radius(0);
        let r2 = rad * rad;
        for (cloud, offset) in [(&r, 0), (&s, r.len())] {
            for i in (0..cloud.len()).step_by(997) {
                let q = cloud[i];
                let n = cloud
                    .iter()
                    .filter(|p| {
                        let d = [p[0] - q[0], p[1] - q[1], p[2] - q[2]];
                        d[0] * d[0] + d[1] * d[1] + d[2] * d[2] < r2
                    })
                    .count()
                    .min(607);
                assert_eq!(counts[0][offset + i], n);
            }
        }
    }

    #[test]
    fn calibration_on_the_bench_pair() {
        let Some(r) = bench("ref.npy") else { return };
        let Some(s) = bench("src.npy") else { return };
        let config = Preset::GeoTransformerKitti.config();
        let pair = Pair {
            id: "bench".into(),
            ref_points: r,
            src_points: s,
            transform: crate::geometry::IDENTITY,
        };
        let cal = calibrate(&config, [Ok::<_, String>(pair)]).unwrap();
        assert_eq!(cal.samples, 1);
        // Independent of the rule: each limit's cumulative count reaches 80 % and the one
        // before does not.
        for h in &cal.histograms {
            let total: u64 = h.iter().sum();
            let l = limit_of(h);
            let upto = |k: usize| h[..k].iter().sum::<u64>() as f64;
            assert!(upto(l) < 0.8 * total as f64 || l == 0);
            assert!(upto(l + 1) >= 0.8 * total as f64);
        }
        eprintln!(
            "bench calibration: limits {:?}, counts per level {:?}, threshold reached: {}",
            cal.limits,
            cal.histograms
                .iter()
                .map(|h| h.iter().sum::<u64>())
                .collect::<Vec<_>>(),
            cal.reached_threshold
        );
        assert_eq!(cal.limits, [55, 52, 47, 43, 52]);
    }

    #[test]
    fn dataset_calibration_with_and_without_augmentation() {
        let dir = tempfile::tempdir().unwrap();
        let bench = super::super::shared_data("bench");
        for f in ["ref.npy", "src.npy"] {
            std::fs::copy(bench.join(f), dir.path().join(f)).unwrap();
        }
        let mut m = super::super::Manifest::new(Some("kitti"), Default::default());
        m.pairs.push(super::super::PairEntry {
            id: "bench".into(),
            ref_path: "ref.npy".into(),
            src_path: "src.npy".into(),
            transform: crate::geometry::IDENTITY,
            extra: Default::default(),
        });
        m.write(dir.path()).unwrap();
        let ds = Dataset::open(dir.path()).unwrap();
        let config = Preset::GeoTransformerKitti.config();
        let plain = calibrate_dataset(&config, &ds, None, usize::MAX, SEED).unwrap();
        let direct = calibrate(&config, [ds.load(0)]).unwrap();
        assert_eq!(plain, direct);
        let aug = Augmentation::KITTI;
        let a = calibrate_dataset(&config, &ds, Some(&aug), 30_000, SEED).unwrap();
        let b = calibrate_dataset(&config, &ds, Some(&aug), 30_000, SEED).unwrap();
        assert_eq!(a, b);
        eprintln!(
            "bench calibration, KITTI augmentation, seed {SEED}: {:?}",
            a.limits
        );
    }

    #[test]
    fn stops_after_the_threshold_and_reports_errors() {
        let Some(r) = bench("ref.npy") else { return };
        let config = Preset::GeoTransformer3DMatch.config();
        // The bench scan at 3DMatch scale: scaled by 1/12 it has enough points at every level.
        let small: Vec<Point> = r.iter().map(|p| p.map(|v| v / 12.0)).collect();
        let pair = Pair {
            id: "p".into(),
            ref_points: small.clone(),
            src_points: small,
            transform: crate::geometry::IDENTITY,
        };
        let samples = (0..5).map(|i| {
            if i < 3 {
                Ok(pair.clone())
            } else {
                Err("unreadable")
            }
        });
        match calibrate(&config, samples) {
            Ok(c) => assert!(c.reached_threshold && c.samples <= 3),
            Err(CalibrationError::Sample { index, .. }) => assert_eq!(index, 3),
            Err(e) => panic!("{e}"),
        }
        let none: Vec<Result<Pair, String>> = Vec::new();
        assert!(matches!(
            calibrate(&config, none),
            Err(CalibrationError::NoSamples)
        ));
    }
}
