//! The capacity of one pair, as `speal register` and `speal eval` plan it: the pyramid's levels
//! (facts §1.4) are built first, points only, in an arena of a few bytes per point, and the
//! capacity holds exactly their sizes. The workspace is then this pair's, not the worst case's
//! (`Capacity::for_points`, every level as large as the input), and the superpoint count is
//! known before the network runs: a model at the wrong scale for the data (the 3DMatch model's
//! 2.5 cm voxels on a forest transect) forms thousands of superpoints, and the transformer's
//! time and memory grow with the square of that count, so such a pair is refused up front.

use std::fmt;

use speal_core::error::CloudId;
use speal_core::input::Point;
use speal_core::pyramid::build::{carve_points, levels_into};
use speal_core::workspace::{Carver, pyramid_region};
use speal_core::{Capacity, Error, ModelConfig};

/// Superpoints per cloud above which [`fit`] refuses a pair by default: several times what the
/// shipped layouts form on the data they are made for (a few hundred per scan, at the coarsest
/// voxel of 4.8–9.6 m on LiDAR and 0.2 m on RGB-D fragments).
pub const DEFAULT_MAX_SUPERPOINTS: u32 = 2048;

/// A capacity fitted to one pair.
#[derive(Debug, Clone, PartialEq)]
pub struct Fitted {
    /// Points per cloud at each level: the larger cloud's count (level 0 the input), the
    /// model's skeleton, worst-case correspondences.
    pub cap: Capacity,
    /// Points of `[ref, src]` at each pyramid level.
    pub levels: Vec<[u32; 2]>,
}

/// Why a pair cannot be planned.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FitError {
    /// The engine's input checks (empty or non-finite clouds, too few points for the model).
    Engine(Error),
    /// A cloud forms more superpoints than the limit.
    TooManySuperpoints {
        /// Which cloud.
        cloud: CloudId,
        /// Its superpoints.
        found: u32,
        /// The limit.
        limit: u32,
        /// The model's coarsest voxel, metres.
        voxel: f32,
        /// The model's first voxel, metres.
        init_voxel: f32,
        /// Index of the coarsest level.
        level: usize,
    },
}

impl FitError {
    /// The cloud the error is about, where it is about one.
    pub fn cloud(&self) -> Option<CloudId> {
        match *self {
            FitError::TooManySuperpoints { cloud, .. } => Some(cloud),
            FitError::Engine(e) => e.cloud(),
        }
    }
}

impl fmt::Display for FitError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            FitError::Engine(e) => write!(f, "{e}"),
            FitError::TooManySuperpoints {
                cloud,
                found,
                limit,
                voxel,
                init_voxel,
                level,
            } => write!(
                f,
                "the {} cloud forms {found} superpoints at the model's coarsest voxel of {voxel} m \
                 ({init_voxel} m × 2^{level}), more than the {limit} allowed: the data is \
                 probably at another scale than the model (check the units, or use a model made \
                 for this kind of scan); time and memory grow with the square of the count, \
                 pass --max-superpoints {found} to run anyway",
                cloud.name()
            ),
        }
    }
}

impl std::error::Error for FitError {}

impl From<Error> for FitError {
    fn from(e: Error) -> Self {
        FitError::Engine(e)
    }
}

/// The capacity of (`src`, `ref_points`) for `config`, refusing a cloud with more than
/// `max_superpoints` superpoints (`None`: no limit). Errors are the pyramid's input checks,
/// found here before any network memory is planned.
pub fn fit(
    config: &ModelConfig,
    src: &[Point],
    ref_points: &[Point],
    max_superpoints: Option<u32>,
) -> Result<Fitted, FitError> {
    let n = src.len().max(ref_points.len()).max(1);
    let points = u32::try_from(n).map_err(|_| Error::CapacityExceeded {
        what: speal_core::error::Resource::InputPoints,
        needed: n as u64,
        capacity: u64::from(u32::MAX),
    })?;
    let mut cap = Capacity::for_points(points);
    cap.skeleton = u32::from(config.skeleton.num_skeleton).max(1);
    cap.validate(config)?;
    let l = config.num_stages();
    let bytes: usize = (0..l)
        .filter_map(|i| pyramid_region(config, &cap, i))
        .map(|r| r.padded())
        .sum();
    let mut arena = vec![0u64; bytes.div_ceil(8)];
    let mut carver = Carver::new(bytemuck::cast_slice_mut(&mut arena))?;
    let regions = carve_points(config, &cap, &mut carver)?;
    let mut keys = vec![0u64; n];
    let levels: Vec<[u32; 2]> = levels_into(config, &cap, regions, &mut keys, ref_points, src)?
        .iter()
        .map(|lv| [lv.n_ref as u32, lv.n_src() as u32])
        .collect();
    let coarsest = levels[l - 1];
    if let Some(limit) = max_superpoints {
        for (cloud, found) in [(CloudId::Ref, coarsest[0]), (CloudId::Src, coarsest[1])] {
            if found > limit {
                return Err(FitError::TooManySuperpoints {
                    cloud,
                    found,
                    limit,
                    voxel: config.voxel_size(l - 1),
                    init_voxel: config.backbone.init_voxel_size,
                    level: l - 1,
                });
            }
        }
    }
    for (s, lv) in levels.iter().enumerate().skip(1) {
        cap.level_points[s] = lv[0].max(lv[1]).max(1);
    }
    cap.validate(config)?;
    Ok(Fitted { cap, levels })
}

/// The capacity of [`speal_core::register_headings`] with `headings` turns of `src`: the
/// levels of every turned copy fitted ([`fit`]) and the largest count of each level kept
/// (grid subsampling of a turned cloud keeps slightly different counts). `headings` 0 or 1:
/// [`fit`] itself.
pub fn fit_headings(
    config: &ModelConfig,
    src: &[Point],
    ref_points: &[Point],
    max_superpoints: Option<u32>,
    headings: u32,
) -> Result<Fitted, FitError> {
    let mut best = fit(config, src, ref_points, max_superpoints)?;
    let mut turned = vec![[0.0f32; 3]; src.len()];
    for k in 1..headings {
        let angle = speal_core::heading::turn_angle(k, headings);
        speal_core::heading::turn_about_z(src, angle, &mut turned)?;
        let next = fit(config, &turned, ref_points, max_superpoints)?;
        for (s, lv) in next.levels.iter().enumerate().skip(1) {
            let v = &mut best.cap.level_points[s];
            *v = (*v).max(lv[0].max(lv[1]));
        }
    }
    best.cap.validate(config)?;
    Ok(best)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::blob::{AlignedBytes, SplitMix64, blob_from_fn};
    use speal_core::tensor::DType;
    use speal_core::workspace::workspace_bytes;
    use speal_core::{Model, Options, Preset, register};

    /// A jittered slab of `side × side × 3` points `step` apart.
    fn cube(side: usize, step: f32, offset: f32) -> Vec<Point> {
        let mut v = Vec::new();
        for i in 0..side {
            for j in 0..side {
                for k in 0..3 {
                    let h = ((i * 7 + j * 13 + k * 29) % 17) as f32 / 17.0;
                    v.push([
                        i as f32 * step + offset + 0.1 * step * h,
                        j as f32 * step - 0.07 * step * h,
                        k as f32 * step + 0.05 * step * h,
                    ]);
                }
            }
        }
        v
    }

    #[test]
    fn fitted_capacity_holds_the_pairs_levels_and_registers_it() {
        let config = Preset::SpealMicro.config();
        let r = cube(40, 0.08, 0.0);
        let s = cube(38, 0.08, 0.04);
        let fitted = fit(&config, &s, &r, None).unwrap();
        let l = config.num_stages();
        assert_eq!(fitted.levels.len(), l);
        assert_eq!(fitted.levels[0], [r.len() as u32, s.len() as u32]);
        for w in fitted.levels.windows(2) {
            assert!(
                w[1][0] <= w[0][0] && w[1][1] <= w[0][1],
                "{:?}",
                fitted.levels
            );
        }
        assert!(fitted.levels[1][0] < r.len() as u32, "{:?}", fitted.levels);
        for s in 1..l {
            let lv = fitted.levels[s];
            assert_eq!(fitted.cap.level(s), lv[0].max(lv[1]));
        }
        let loose = Capacity::for_points(r.len() as u32);
        assert!(workspace_bytes(&config, &fitted.cap) < workspace_bytes(&config, &loose));
        // The pair fits the fitted capacity exactly: the engine builds the same levels.
        let mut rng = SplitMix64(3);
        let bytes = blob_from_fn(&config, DType::F32, |name, shape| {
            rng.scaled_values(name, shape)
        })
        .unwrap();
        let blob = AlignedBytes::copy_from(&bytes);
        let model = Model::open(blob.as_slice()).unwrap();
        let mut arena = vec![0u64; workspace_bytes(&config, &fitted.cap).div_ceil(8)];
        let out = register(
            &model,
            &fitted.cap,
            bytemuck::cast_slice_mut(&mut arena),
            &s,
            &r,
            Options::default(),
        );
        assert!(out.is_ok(), "{:?}", out.err());
    }

    #[test]
    fn too_many_superpoints_are_refused_with_the_voxel_and_the_count() {
        let config = Preset::SpealMicro.config();
        let r = cube(40, 0.08, 0.0);
        let s = cube(40, 0.08, 0.0);
        let found = fit(&config, &s, &r, None).unwrap().levels[config.num_stages() - 1][0];
        let e = fit(&config, &s, &r, Some(found - 1)).unwrap_err();
        assert_eq!(e.cloud(), Some(CloudId::Ref));
        let text = e.to_string();
        let voxel = config.voxel_size(config.num_stages() - 1);
        for part in [
            format!("{found} superpoints"),
            format!("{voxel} m"),
            format!("--max-superpoints {found}"),
        ] {
            assert!(text.contains(&part), "{text}");
        }
        assert!(fit(&config, &s, &r, Some(found)).is_ok());
    }

    #[test]
    fn input_errors_come_before_any_planning() {
        let config = Preset::SpealMicro.config();
        let r = cube(6, 0.08, 0.0);
        let mut s = r.clone();
        s[3][1] = f32::NAN;
        assert_eq!(
            fit(&config, &s, &r, None).unwrap_err(),
            FitError::Engine(Error::NonFiniteCoordinate {
                cloud: CloudId::Src,
                index: 3
            })
        );
        assert_eq!(
            fit(&config, &[], &r, None).unwrap_err(),
            FitError::Engine(Error::EmptyCloud {
                cloud: CloudId::Src
            })
        );
    }
}
