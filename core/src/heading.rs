//! Heading search around [`crate::register`].
//!
//! A model learns the relative headings its training drew (`speal-lidar`: within ±45° about
//! the vertical, gravity-aligned clouds): scans of one drive, or blocks in one georeferenced
//! frame. For two clouds in unrelated horizontal frames, [`register_headings`] turns the
//! source about the vertical axis `z` by `k · 360° / n` for `k < n`, registers each turned
//! copy, and keeps the hypothesis with the most inliers (facts §5.5, the same count LGR
//! ranks its own hypotheses by). With `n = 4` the turns are 90° apart, so every relative
//! heading lies within 45° of one of them.
//!
//! The winner is registered last, so the returned [`RegisterOutput`] borrows its results:
//! when it is not the last hypothesis it is registered once more (the same bits).

use crate::error::{Error, Resource, Result};
use crate::input::Point;
use crate::model::Model;
use crate::register::{Options, RegisterOutput, register};
use crate::registration::Transform;
use crate::workspace::Capacity;

/// The turn of hypothesis `k` of `n`, radians: `k · 2π / n`.
pub fn turn_angle(k: u32, n: u32) -> f32 {
    if n <= 1 {
        return 0.0;
    }
    (core::f64::consts::TAU * f64::from(k) / f64::from(n)) as f32
}

/// `out[i] = R_z(angle) · points[i]`; `out` must hold `points.len()` points.
pub fn turn_about_z(points: &[Point], angle: f32, out: &mut [Point]) -> Result<()> {
    let capacity = out.len() as u64;
    let out = out.get_mut(..points.len()).ok_or(Error::CapacityExceeded {
        what: Resource::InputPoints,
        needed: points.len() as u64,
        capacity,
    })?;
    let (s, c) = (libm::sinf(angle), libm::cosf(angle));
    for (o, p) in out.iter_mut().zip(points) {
        *o = [c * p[0] - s * p[1], s * p[0] + c * p[1], p[2]];
    }
    Ok(())
}

/// `t · R_z(angle)`: a transform of the turned source expressed for the source as given.
pub fn compose_turn(t: &Transform, angle: f32) -> Transform {
    let (s, c) = (libm::sinf(angle), libm::cosf(angle));
    let mut out = *t;
    for (row, src) in out.iter_mut().zip(t).take(3) {
        row[0] = src[0] * c + src[1] * s;
        row[1] = -src[0] * s + src[1] * c;
    }
    out
}

/// Which hypothesis [`register_headings`] kept.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Heading {
    /// Its index `k` (of `n`).
    pub hypothesis: u32,
    /// Its turn about `z`, radians ([`turn_angle`]).
    pub angle: f32,
}

/// Registers `src` to `ref_points` under `headings` turns of the source about `z` (0 and 1:
/// the source as given, one call of [`register`]) and returns the hypothesis with the most
/// inliers (the first on a tie). `turned` holds the turned source (`src.len()` points); `cap`
/// must fit every turned copy (grid subsampling of a turned cloud keeps slightly different
/// counts per level).
///
/// The output's `transform` maps `src` as given into the reference frame; its
/// correspondences and the source cloud's intermediate results are those of the turned
/// source (turn them back by `R_z(−angle)` to compare with `src`).
///
/// Errors: a hypothesis that fails is skipped; when every one fails, the first one's error.
#[allow(clippy::too_many_arguments)]
pub fn register_headings<'w>(
    model: &Model<'_>,
    cap: &Capacity,
    arena: &'w mut [u8],
    turned: &mut [Point],
    src: &[Point],
    ref_points: &[Point],
    options: Options,
    headings: u32,
) -> Result<(RegisterOutput<'w>, Heading)> {
    let n = headings.max(1);
    if n == 1 {
        let out = register(model, cap, arena, src, ref_points, options)?;
        let heading = Heading {
            hypothesis: 0,
            angle: 0.0,
        };
        return Ok((out, heading));
    }
    let mut best: Option<(u32, u32)> = None;
    let mut first_error = None;
    for k in 0..n {
        turn_about_z(src, turn_angle(k, n), turned)?;
        let turned = &turned[..src.len()];
        match register(model, cap, arena, turned, ref_points, options) {
            Ok(out) => {
                if best.is_none_or(|(_, inliers)| out.inliers > inliers) {
                    best = Some((k, out.inliers));
                }
            }
            Err(e) => {
                first_error.get_or_insert(e);
            }
        }
    }
    let Some((k, _)) = best else {
        return Err(first_error.unwrap_or(Error::Internal));
    };
    let angle = turn_angle(k, n);
    turn_about_z(src, angle, turned)?;
    let mut out = register(model, cap, arena, &turned[..src.len()], ref_points, options)?;
    out.transform = compose_turn(&out.transform, angle);
    Ok((
        out,
        Heading {
            hypothesis: k,
            angle,
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn apply(t: &Transform, p: Point) -> Point {
        core::array::from_fn(|i| t[i][0] * p[0] + t[i][1] * p[1] + t[i][2] * p[2] + t[i][3])
    }

    #[test]
    fn composed_turn_maps_the_given_source_as_the_turned_one() {
        // A transform of the turned source, composed with the turn, maps each given point
        // where the transform maps its turned copy.
        let (a, b) = (0.3f32, -1.1f32);
        let t: Transform = [
            [libm::cosf(a), -libm::sinf(a), 0.0, 4.0],
            [libm::sinf(a), libm::cosf(a), 0.0, -2.0],
            [0.0, 0.0, 1.0, 0.5],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let pts = [[1.0, 2.0, 3.0], [-4.0, 0.5, 0.0], [10.0, -7.0, 2.0]];
        let mut turned = [[0.0; 3]; 3];
        turn_about_z(&pts, b, &mut turned).unwrap();
        let composed = compose_turn(&t, b);
        for (p, q) in pts.iter().zip(&turned) {
            let (x, y) = (apply(&composed, *p), apply(&t, *q));
            for i in 0..3 {
                assert!((x[i] - y[i]).abs() < 1e-5, "{x:?} {y:?}");
            }
        }
        assert_eq!(composed[3], [0.0, 0.0, 0.0, 1.0]);
    }

    #[test]
    fn turns_cover_the_circle() {
        assert_eq!(turn_angle(0, 4), 0.0);
        assert!((turn_angle(1, 4) - core::f32::consts::FRAC_PI_2).abs() < 1e-6);
        assert!((turn_angle(3, 4) - 3.0 * core::f32::consts::FRAC_PI_2).abs() < 1e-6);
        assert_eq!(turn_angle(5, 1), 0.0);
        let mut short = [[0.0; 3]; 1];
        assert_eq!(
            turn_about_z(&[[1.0, 0.0, 0.0]; 2], 0.1, &mut short),
            Err(Error::CapacityExceeded {
                what: Resource::InputPoints,
                needed: 2,
                capacity: 1,
            })
        );
    }
}
