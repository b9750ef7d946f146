//! Procedural forest plots of the `forest` setting (after GermanyForest3D's plots in
//! south-west Germany: mixed conifer and broadleaf stands on hilly ground): terrain relief,
//! trunks, branching broadleaf crowns, layered conifer crowns, undergrowth, leaf-on and
//! leaf-off.
//!
//! Leaf-off removes the broadleaf foliage and thins the undergrowth; conifers keep their
//! needles. Trunks and branches are solid cylinders, foliage porous ellipsoids.

use rand::Rng;

use super::raycast::{Heightfield, Prim, Scene, Shape, V3};

/// Which parts appear in which season.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Part {
    Wood,
    Needles,
    Leaves,
    Undergrowth,
}

/// A plot: its terrain and parts, from which scenes of either season are built.
#[derive(Debug)]
pub struct Plot {
    terrain: Heightfield,
    parts: Vec<(Part, Prim)>,
    /// The plot is the square `[-half, half]²`.
    pub half: f64,
}

impl Plot {
    /// Generates a plot of `2·half` metres square.
    pub fn generate(rng: &mut impl Rng, half: f64) -> Self {
        let waves: Vec<(f64, f64, f64, f64)> = (0..3)
            .map(|_| {
                let wl = rng.random_range(80.0..300.0);
                let dir = rng.random_range(0.0..std::f64::consts::TAU);
                let k = std::f64::consts::TAU / wl;
                (
                    k * dir.cos(),
                    k * dir.sin(),
                    rng.random_range(0.0..std::f64::consts::TAU),
                    rng.random_range(1.0..6.0),
                )
            })
            .collect();
        let n = (2.0 * half) as usize + 1;
        let terrain = Heightfield::from_fn(-half, -half, 1.0, n, n, |x, y| {
            waves
                .iter()
                .map(|&(kx, ky, ph, a)| a * (kx * x + ky * y + ph).sin())
                .sum()
        });
        let conifer_share = rng.random_range(0.1..0.9);
        let stems_per_ha = rng.random_range(250.0..600.0);
        let area = (2.0 * half).powi(2);
        let n_trees = (stems_per_ha * area / 10_000.0) as usize;
        let mut parts = Vec::new();
        let mut stems: Vec<(f64, f64)> = Vec::new();
        let mut tries = 0;
        while stems.len() < n_trees && tries < 20 * n_trees {
            tries += 1;
            let x = rng.random_range(-half..half);
            let y = rng.random_range(-half..half);
            if stems.iter().any(|&(sx, sy)| (sx - x).hypot(sy - y) < 2.5) {
                continue;
            }
            stems.push((x, y));
            let g = terrain.height(x, y);
            if rng.random_bool(conifer_share) {
                conifer(rng, &mut parts, x, y, g);
            } else {
                broadleaf(rng, &mut parts, x, y, g);
            }
        }
        let n_shrubs = (area / 30.0) as usize;
        for _ in 0..n_shrubs {
            let x = rng.random_range(-half..half);
            let y = rng.random_range(-half..half);
            let g = terrain.height(x, y);
            let r = rng.random_range(0.4..1.5);
            parts.push((
                Part::Undergrowth,
                Prim::porous(
                    Shape::Ellipsoid {
                        center: V3::new(x, y, g + 0.5 * r),
                        radii: V3::new(r, r * rng.random_range(0.7..1.4), 0.7 * r),
                    },
                    0.6,
                ),
            ));
        }
        Plot {
            terrain,
            parts,
            half,
        }
    }

    /// The ground height at `(x, y)`.
    pub fn ground(&self, x: f64, y: f64) -> f64 {
        self.terrain.height(x, y)
    }

    /// The scene in one season.
    pub fn scene(&self, leaf_on: bool) -> Scene {
        let prims = self
            .parts
            .iter()
            .filter_map(|&(part, prim)| match part {
                Part::Leaves if !leaf_on => None,
                Part::Undergrowth if !leaf_on => Some(Prim {
                    opacity: prim.opacity * 0.4,
                    ..prim
                }),
                _ => Some(prim),
            })
            .collect();
        Scene::new(self.terrain.clone(), prims, 3.0)
    }
}

fn conifer(rng: &mut impl Rng, parts: &mut Vec<(Part, Prim)>, x: f64, y: f64, g: f64) {
    let h = rng.random_range(15.0..35.0);
    let r_trunk = h * rng.random_range(0.008..0.014);
    parts.push((
        Part::Wood,
        Prim::solid(Shape::Cylinder {
            a: V3::new(x, y, g - 0.3),
            b: V3::new(x, y, g + 0.95 * h),
            radius: r_trunk,
        }),
    ));
    // Layered crown: discs narrowing to the top over the upper 40–70 %.
    let base = h * rng.random_range(0.3..0.6);
    let r_max = h * rng.random_range(0.1..0.16);
    let layers = 5;
    for k in 0..layers {
        let f = k as f64 / layers as f64;
        let z = base + f * (h - base);
        let r = r_max * (1.0 - f) + 0.3;
        parts.push((
            Part::Needles,
            Prim::porous(
                Shape::Ellipsoid {
                    center: V3::new(x, y, g + z),
                    radii: V3::new(r, r, (h - base) / layers as f64 * 0.8),
                },
                0.7,
            ),
        ));
    }
}

fn broadleaf(rng: &mut impl Rng, parts: &mut Vec<(Part, Prim)>, x: f64, y: f64, g: f64) {
    let h = rng.random_range(15.0..32.0);
    let r_trunk = h * rng.random_range(0.01..0.018);
    let fork = h * rng.random_range(0.35..0.55);
    let top = V3::new(x, y, g + fork);
    parts.push((
        Part::Wood,
        Prim::solid(Shape::Cylinder {
            a: V3::new(x, y, g - 0.3),
            b: top,
            radius: r_trunk,
        }),
    ));
    let spread = h * rng.random_range(0.15..0.25);
    for _ in 0..rng.random_range(3..6) {
        let az = rng.random_range(0.0..std::f64::consts::TAU);
        let rise = rng.random_range(0.5..1.0) * (h - fork);
        let out = spread * rng.random_range(0.5..1.0);
        let end = top + V3::new(out * az.cos(), out * az.sin(), rise * 0.7);
        parts.push((
            Part::Wood,
            Prim::solid(Shape::Cylinder {
                a: top,
                b: end,
                radius: r_trunk * 0.45,
            }),
        ));
        for _ in 0..rng.random_range(1..3) {
            let az2 = az + rng.random_range(-0.8..0.8);
            let l = rng.random_range(1.5..4.0);
            let tip = end + V3::new(l * az2.cos(), l * az2.sin(), rng.random_range(0.5..2.5));
            parts.push((
                Part::Wood,
                Prim::solid(Shape::Cylinder {
                    a: end,
                    b: tip,
                    radius: r_trunk * 0.2,
                }),
            ));
            let r = rng.random_range(1.5..3.0);
            parts.push((
                Part::Leaves,
                Prim::porous(
                    Shape::Ellipsoid {
                        center: tip,
                        radii: V3::new(r, r, 0.7 * r),
                    },
                    0.75,
                ),
            ));
        }
    }
}
