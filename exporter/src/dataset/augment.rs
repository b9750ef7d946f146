//! Training augmentation (facts §6.5) and the training point limit (facts §1.2), as pure
//! functions of a loaded [`Pair`] and a seeded random number generator.
//!
//! KITTI, in this order, updating the ground truth `(R, t)` (src → ref) with every step:
//! 1. noise: every coordinate of both clouds `+= (U[0,1) − 0.5) · 0.01` (uniform ±0.005 m);
//! 2. rotation `A` = Euler `zyx` with three angles `U[0, 2π)` (extrinsic:
//!    `A = R_x(γ) R_y(β) R_z(α)`; [`Rotation::Full`], the official draw) or, for gravity-aligned
//!    data, a heading `α ~ U[0, 2π)` (or `U(−h, h)` for a heading bound `h < 180°`) with tilts
//!    `β, γ ~ U(−θ, θ)` ([`Rotation::Gravity`]),
//!    applied with probability ½ to the reference
//!    (`ref ← A ref, R ← A R, t ← A t`), otherwise to the source (`src ← A src, R ← R Aᵀ`);
//! 3. scale `s = 0.8 + 0.4 · U[0,1)`: both clouds and `t` times `s`;
//! 4. shift `a, b ~ U(−2, 2)³`: `ref += a, src += b, t ← t + a − R b`.
//!
//! 3DMatch: the rotation step first, then uniform noise ±0.0025 on both clouds; no scale, no
//! shift. Points are transformed in f64 and rounded once to f32.
//!
//! [`point_limit`] keeps a random subset of `limit` points of a larger cloud (the official
//! loader keeps the first `limit` entries of a random permutation; training limit 30 000),
//! applied when loading, before augmentation.

use rand::Rng;
use serde::{Deserialize, Serialize};
use speal_core::input::Point;

use super::Pair;
use crate::geometry::{self, Matrix4};

/// The point limit of training (facts §1.2).
pub const TRAIN_POINT_LIMIT: usize = 30_000;

/// The random rotation of [`augment`].
///
/// The official draw ([`Rotation::Full`]) turns clouds to any attitude, so that a model must
/// learn invariance to all of SO(3). Vehicle LiDAR, stereo rigs on a car and georeferenced
/// airborne scans share the gravity direction to a few degrees; a model trained with
/// [`Rotation::Gravity`] learns only the heading (and small tilts) and needs far fewer steps,
/// but it expects inputs with z up (within about the tilt it was trained with).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Rotation {
    /// Euler `zyx` angles all `U[0, 2π)` (facts §6.5).
    Full,
    /// Heading about z `U[0, 2π)`, or `U(−max_heading_deg, max_heading_deg)` when that is
    /// under 180°; the y and x angles `U(−max_tilt_deg, max_tilt_deg)`.
    Gravity {
        /// Largest tilt about y and about x, degrees.
        max_tilt_deg: f64,
        /// Largest heading change, degrees: 180 (the default, also for runs recorded before
        /// the bound existed) turns the clouds to any heading. A bound fits data whose two
        /// clouds face about the same way (scans of one drive, georeferenced blocks); the
        /// model then expects relative headings within it.
        #[serde(default = "any_heading")]
        max_heading_deg: f64,
    },
}

/// The heading bound of [`Rotation::Gravity`] that allows any heading.
pub const ANY_HEADING_DEG: f64 = 180.0;

fn any_heading() -> f64 {
    ANY_HEADING_DEG
}

/// Which augmentation (facts §6.5).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Augmentation {
    /// Full width of the uniform coordinate noise (KITTI 0.01, 3DMatch 0.005): each coordinate
    /// moves by `(U[0,1) − 0.5) · noise`.
    pub noise: f64,
    /// Noise after the rotation (3DMatch) instead of first (KITTI).
    pub noise_after_rotation: bool,
    /// Random scale range `[lo, hi)`; `None`: no scaling.
    pub scale: Option<(f64, f64)>,
    /// Per-axis shift bound `b`: `U(−b, b)` per cloud; `None`: no shift.
    pub shift: Option<f64>,
    /// The random rotation.
    pub rotation: Rotation,
}

impl Augmentation {
    /// The KITTI augmentation: noise 0.01, rotation, scale 0.8–1.2, shift 2 m.
    pub const KITTI: Augmentation = Augmentation {
        noise: 0.01,
        noise_after_rotation: false,
        scale: Some((0.8, 1.2)),
        shift: Some(2.0),
        rotation: Rotation::Full,
    };

    /// The 3DMatch augmentation: rotation, then noise 0.005.
    pub const THREEDMATCH: Augmentation = Augmentation {
        noise: 0.005,
        noise_after_rotation: true,
        scale: None,
        shift: None,
        rotation: Rotation::Full,
    };

    /// This augmentation with `rotation` instead.
    pub const fn with_rotation(self, rotation: Rotation) -> Augmentation {
        Augmentation { rotation, ..self }
    }
}

/// Which cloud the random rotation turned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rotated {
    /// The reference.
    Ref,
    /// The source.
    Src,
}

/// The random draws of one [`augment`] call.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Draws {
    /// Euler angles `(α, β, γ)` about z, y, x, radians.
    pub angles: [f64; 3],
    /// The rotation `A = R_x(γ) R_y(β) R_z(α)`.
    pub rotation: Matrix4,
    /// The cloud `A` was applied to.
    pub rotated: Rotated,
    /// The scale (1 without scaling).
    pub scale: f64,
    /// Shift of the reference, `a`.
    pub shift_ref: [f64; 3],
    /// Shift of the source, `b`.
    pub shift_src: [f64; 3],
}

/// `R_x(γ) R_y(β) R_z(α)`: the extrinsic `zyx` Euler rotation of angles `(α, β, γ)`.
pub fn euler_zyx(angles: [f64; 3]) -> Matrix4 {
    let [a, b, g] = angles;
    let rz = geometry::axis_angle([0.0, 0.0, 1.0], a, [0.0; 3]);
    let ry = geometry::axis_angle([0.0, 1.0, 0.0], b, [0.0; 3]);
    let rx = geometry::axis_angle([1.0, 0.0, 0.0], g, [0.0; 3]);
    geometry::compose(&rx, &geometry::compose(&ry, &rz))
}

fn add_noise(points: &mut [Point], width: f64, rng: &mut impl Rng) {
    for p in points {
        for c in p.iter_mut() {
            *c = (f64::from(*c) + (rng.random::<f64>() - 0.5) * width) as f32;
        }
    }
}

fn map_points(points: &mut [Point], f: impl Fn([f64; 3]) -> [f64; 3]) {
    for p in points {
        *p = f(p.map(f64::from)).map(|v| v as f32);
    }
}

/// The pair augmented as `aug` says (module docs), with the ground truth updated, and the
/// draws made.
pub fn augment(pair: &Pair, aug: &Augmentation, rng: &mut impl Rng) -> (Pair, Draws) {
    let mut out = pair.clone();
    let noise = |out: &mut Pair, rng: &mut _| {
        if aug.noise > 0.0 {
            add_noise(&mut out.ref_points, aug.noise, rng);
            add_noise(&mut out.src_points, aug.noise, rng);
        }
    };
    if !aug.noise_after_rotation {
        noise(&mut out, rng);
    }
    let tau = std::f64::consts::TAU;
    let angles = match aug.rotation {
        Rotation::Full => [0, 1, 2].map(|_| rng.random::<f64>() * tau),
        Rotation::Gravity {
            max_tilt_deg,
            max_heading_deg,
        } => {
            let tilt = max_tilt_deg.to_radians();
            let heading = max_heading_deg.to_radians();
            [0, 1, 2].map(|i| {
                let u = rng.random::<f64>();
                if i == 0 {
                    if max_heading_deg >= ANY_HEADING_DEG {
                        u * tau
                    } else {
                        (2.0 * u - 1.0) * heading
                    }
                } else {
                    (2.0 * u - 1.0) * tilt
                }
            })
        }
    };
    let a = euler_zyx(angles);
    let rotated = if rng.random::<f64>() > 0.5 {
        Rotated::Ref
    } else {
        Rotated::Src
    };
    let mut t = out.transform;
    match rotated {
        Rotated::Ref => {
            map_points(&mut out.ref_points, |p| geometry::apply(&a, p));
            t = geometry::compose(&a, &t);
        }
        Rotated::Src => {
            map_points(&mut out.src_points, |p| geometry::apply(&a, p));
            t = geometry::compose(&t, &geometry::inverse(&a));
        }
    }
    if aug.noise_after_rotation {
        noise(&mut out, rng);
    }
    let scale = match aug.scale {
        Some((lo, hi)) => lo + (hi - lo) * rng.random::<f64>(),
        None => 1.0,
    };
    if aug.scale.is_some() {
        map_points(&mut out.ref_points, |p| p.map(|v| v * scale));
        map_points(&mut out.src_points, |p| p.map(|v| v * scale));
        for row in t.iter_mut().take(3) {
            row[3] *= scale;
        }
    }
    let (mut shift_ref, mut shift_src) = ([0.0; 3], [0.0; 3]);
    if let Some(b) = aug.shift {
        shift_ref = [0, 1, 2].map(|_| (rng.random::<f64>() * 2.0 - 1.0) * b);
        shift_src = [0, 1, 2].map(|_| (rng.random::<f64>() * 2.0 - 1.0) * b);
        map_points(&mut out.ref_points, |p| {
            core::array::from_fn(|i| p[i] + shift_ref[i])
        });
        map_points(&mut out.src_points, |p| {
            core::array::from_fn(|i| p[i] + shift_src[i])
        });
        for i in 0..3 {
            let rb: f64 = (0..3).map(|k| t[i][k] * shift_src[k]).sum();
            t[i][3] += shift_ref[i] - rb;
        }
    }
    out.transform = t;
    let draws = Draws {
        angles,
        rotation: a,
        rotated,
        scale,
        shift_ref,
        shift_src,
    };
    (out, draws)
}

/// At most `limit` points: a cloud with more keeps a random subset of `limit` of them (in
/// random order); a smaller one is returned as it is.
pub fn limit_points(points: &[Point], limit: usize, rng: &mut impl Rng) -> Vec<Point> {
    if points.len() <= limit {
        return points.to_vec();
    }
    rand::seq::index::sample(rng, points.len(), limit)
        .into_iter()
        .map(|i| points[i])
        .collect()
}

/// [`limit_points`] on both clouds of a pair (reference first).
pub fn point_limit(pair: &Pair, limit: usize, rng: &mut impl Rng) -> Pair {
    Pair {
        id: pair.id.clone(),
        ref_points: limit_points(&pair.ref_points, limit, rng),
        src_points: limit_points(&pair.src_points, limit, rng),
        transform: pair.transform,
    }
}

/// A training sample (facts §1.2, §6.5): the point limit, then the augmentation.
pub fn training_sample(pair: &Pair, limit: usize, aug: &Augmentation, rng: &mut impl Rng) -> Pair {
    augment(&point_limit(pair, limit, rng), aug, rng).0
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::axis_angle;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// A pair whose source is the reference mapped by the inverse of its ground truth, so
    /// `gt · src[i] = ref[i]` exactly (up to f32 rounding).
    fn exact_pair() -> Pair {
        let gt = axis_angle([0.2, 1.0, -0.4], 0.7, [3.0, -1.5, 0.4]);
        let inv = geometry::inverse(&gt);
        let mut r = crate::blob::SplitMix64(11);
        let ref_points: Vec<Point> = (0..500)
            .map(|_| [0, 1, 2].map(|_| r.next_f32() * 20.0))
            .collect();
        let src_points = ref_points
            .iter()
            .map(|p| geometry::apply_f32(&inv, *p))
            .collect();
        Pair {
            id: "x".into(),
            ref_points,
            src_points,
            transform: gt,
        }
    }

    fn max_residual(p: &Pair) -> f64 {
        p.ref_points
            .iter()
            .zip(&p.src_points)
            .map(|(r, s)| {
                let m = geometry::apply(&p.transform, s.map(f64::from));
                (0..3)
                    .map(|i| (m[i] - f64::from(r[i])).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .fold(0.0, f64::max)
    }

    #[test]
    fn ground_truth_still_aligns_the_pair() {
        let pair = exact_pair();
        assert!(max_residual(&pair) < 1e-4);
        for seed in 0..20 {
            for aug in [Augmentation::KITTI, Augmentation::THREEDMATCH, GRAVITY] {
                let quiet = Augmentation { noise: 0.0, ..aug };
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let (out, d) = augment(&pair, &quiet, &mut rng);
                assert!(geometry::is_rigid(&out.transform, 1e-9));
                // f32 rounding of coordinates up to ~50 m after scale and shift.
                assert!(
                    max_residual(&out) < 2e-4,
                    "seed {seed}: {}",
                    max_residual(&out)
                );
                let _ = d;
                // With noise, every point moves by at most the noise of both clouds (each
                // coordinate ±noise/2, rotated and scaled by s ≤ 1.2).
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let (noisy, d) = augment(&pair, &aug, &mut rng);
                let bound = 2.0 * d.scale * 3f64.sqrt() * aug.noise / 2.0 + 2e-4;
                assert!(max_residual(&noisy) < bound);
                assert!(max_residual(&noisy) > aug.noise / 10.0);
            }
        }
    }

    #[test]
    fn deterministic_per_seed() {
        let pair = exact_pair();
        let run = |seed| {
            augment(
                &pair,
                &Augmentation::KITTI,
                &mut ChaCha8Rng::seed_from_u64(seed),
            )
        };
        assert_eq!(run(3), run(3));
        assert_ne!(run(3).0, run(4).0);
        let lim = |seed| point_limit(&pair, 100, &mut ChaCha8Rng::seed_from_u64(seed));
        assert_eq!(lim(1), lim(1));
        assert_ne!(lim(1), lim(2));
    }

    #[test]
    fn draws_stay_in_their_ranges() {
        let pair = exact_pair();
        let mut rng = ChaCha8Rng::seed_from_u64(99);
        let mut refs = 0;
        let n = 400;
        let (mut smin, mut smax) = (f64::INFINITY, f64::NEG_INFINITY);
        for _ in 0..n {
            let (out, d) = augment(&pair, &Augmentation::KITTI, &mut rng);
            assert!(
                d.angles
                    .iter()
                    .all(|&a| (0.0..std::f64::consts::TAU).contains(&a))
            );
            assert!((0.8..1.2).contains(&d.scale));
            smin = smin.min(d.scale);
            smax = smax.max(d.scale);
            assert!(
                d.shift_ref
                    .iter()
                    .chain(&d.shift_src)
                    .all(|v| (-2.0..2.0).contains(v))
            );
            let want = euler_zyx(d.angles);
            assert_eq!(d.rotation, want);
            refs += usize::from(d.rotated == Rotated::Ref);
            // The unrotated cloud is only scaled and shifted (and noised): recover it.
            let (cloud, orig, shift) = match d.rotated {
                Rotated::Ref => (&out.src_points, &pair.src_points, d.shift_src),
                Rotated::Src => (&out.ref_points, &pair.ref_points, d.shift_ref),
            };
            for (o, p) in cloud.iter().zip(orig) {
                for i in 0..3 {
                    let noise = (f64::from(o[i]) - shift[i]) / d.scale - f64::from(p[i]);
                    assert!(noise.abs() <= 0.005 + 1e-4, "{noise}");
                }
            }
            let (_, d3) = augment(&pair, &Augmentation::THREEDMATCH, &mut rng);
            assert_eq!((d3.scale, d3.shift_ref), (1.0, [0.0; 3]));
        }
        // Binomial(400, ½): 4 standard deviations is ±40.
        assert!((160..=240).contains(&refs), "{refs}");
        assert!(smin < 0.85 && smax > 1.15);
    }

    const GRAVITY: Augmentation = Augmentation::KITTI.with_rotation(Rotation::Gravity {
        max_tilt_deg: 5.0,
        max_heading_deg: ANY_HEADING_DEG,
    });

    #[test]
    fn heading_bound_limits_the_heading() {
        let pair = exact_pair();
        let bounded = Augmentation::KITTI.with_rotation(Rotation::Gravity {
            max_tilt_deg: 5.0,
            max_heading_deg: 30.0,
        });
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for _ in 0..400 {
            let (out, d) = augment(&pair, &bounded, &mut rng);
            let h = d.angles[0].to_degrees();
            assert!(h.abs() < 30.0, "{h}");
            (lo, hi) = (lo.min(h), hi.max(h));
            assert!(max_residual(&out) < 0.05);
        }
        assert!(lo < -25.0 && hi > 25.0, "{lo} {hi}");
        // A run recorded without the bound reads back as any heading.
        let old: Rotation = serde_json::from_str(r#"{"gravity":{"max_tilt_deg":5.0}}"#).unwrap();
        assert_eq!(old, GRAVITY.rotation);
    }

    #[test]
    fn gravity_rotation_turns_the_heading_and_tilts_a_little() {
        let pair = exact_pair();
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let (mut max_tilt, mut headings) = (0f64, Vec::new());
        for _ in 0..400 {
            let (_, d) = augment(&pair, &GRAVITY, &mut rng);
            assert!((0.0..std::f64::consts::TAU).contains(&d.angles[0]));
            assert!(d.angles[1..].iter().all(|a| a.abs() < 5f64.to_radians()));
            assert_eq!(d.rotation, euler_zyx(d.angles));
            // The angle between the turned vertical A·e_z and e_z.
            let tilt = d.rotation[2][2].clamp(-1.0, 1.0).acos().to_degrees();
            max_tilt = max_tilt.max(tilt);
            headings.push(d.angles[0]);
        }
        // Two tilts of at most 5° each leave the vertical within √2·5°; they reach past 5°.
        assert!(max_tilt < 5.0 * 2f64.sqrt() && max_tilt > 4.0, "{max_tilt}");
        headings.sort_by(f64::total_cmp);
        assert!(headings[0] < 0.1 && headings[399] > std::f64::consts::TAU - 0.1);
    }

    #[test]
    fn point_limit_keeps_a_subset() {
        let pair = exact_pair();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let small = point_limit(&pair, 1000, &mut rng);
        assert_eq!(small, pair);
        let cut = point_limit(&pair, 120, &mut rng);
        assert_eq!((cut.ref_points.len(), cut.src_points.len()), (120, 120));
        let mut seen = std::collections::HashSet::new();
        for p in &cut.ref_points {
            assert!(pair.ref_points.contains(p));
            assert!(seen.insert(p.map(f32::to_bits)));
        }
    }

    #[test]
    fn euler_is_extrinsic_zyx() {
        // γ about x only, then β about y only, then α about z only, against axis_angle.
        let e = euler_zyx([0.0, 0.0, 0.4]);
        let x = axis_angle([1.0, 0.0, 0.0], 0.4, [0.0; 3]);
        assert_eq!(e, x);
        // Extrinsic order: z first, so a point on x is turned into the xy plane first.
        let m = euler_zyx([
            std::f64::consts::FRAC_PI_2,
            std::f64::consts::FRAC_PI_2,
            0.0,
        ]);
        let p = geometry::apply(&m, [1.0, 0.0, 0.0]);
        // R_z(90°)·x = y; R_y(90°)·y = y.
        assert!((p[1] - 1.0).abs() < 1e-12 && p[0].abs() < 1e-12 && p[2].abs() < 1e-12);
    }
}
