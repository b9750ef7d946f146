//! Procedural street and rural scenes of the `kitti` and `kitti-cs` settings (after KITTI
//! Odometry's residential, city and country roads): a winding road over terrain with relief,
//! buildings, walls and fences, trees with trunks and crowns, bushes, parked cars and poles
//! along it.
//!
//! The road follows `y = road(x)`; the vehicle drives along it, so a pair's poses differ by
//! the road's heading (yaw) and slope (pitch), plus a small random roll and pitch of the car.

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use rand::Rng;

use super::raycast::{Heightfield, Prim, Scene, Shape, V3};

/// The kind of scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// Residential / city street: buildings close to the road, walls, parked cars, poles.
    Street,
    /// Country road: hills, fields, fences, tree rows, a few farm buildings.
    Rural,
}

impl Kind {
    /// The manifest name.
    pub fn name(self) -> &'static str {
        match self {
            Kind::Street => "street",
            Kind::Rural => "rural",
        }
    }
}

/// A generated road scene.
#[derive(Debug)]
pub struct RoadScene {
    /// Street or rural.
    pub kind: Kind,
    /// The geometry.
    pub scene: Scene,
    road: Road,
}

/// Half-extent of the scene along and across the road, metres.
const EXTENT_X: (f64, f64) = (-150.0, 170.0);
const EXTENT_Y: f64 = 150.0;
/// Half width of the flat road corridor, metres.
const ROAD_HALF: f64 = 5.0;
/// The road follows this share of the terrain relief along its centre line.
const ROAD_GRADE: f64 = 0.35;

#[derive(Debug, Clone)]
struct Road {
    amp: f64,
    wavelength: f64,
    phase: f64,
}

impl Road {
    fn y(&self, x: f64) -> f64 {
        self.amp * (std::f64::consts::TAU * x / self.wavelength + self.phase).sin()
    }
    fn dy(&self, x: f64) -> f64 {
        self.amp * std::f64::consts::TAU / self.wavelength
            * (std::f64::consts::TAU * x / self.wavelength + self.phase).cos()
    }
    /// Point at `x` shifted by `lateral` metres to the left of the driving direction.
    fn offset(&self, x: f64, lateral: f64) -> (f64, f64, f64) {
        let yaw = self.dy(x).atan();
        let (s, c) = yaw.sin_cos();
        (x - s * lateral, self.y(x) + c * lateral, yaw)
    }
}

/// Random relief: a sum of a few sinusoids.
fn relief<R: Rng>(rng: &mut R, amplitude: f64) -> impl Fn(f64, f64) -> f64 + use<R> {
    let waves: Vec<(f64, f64, f64, f64)> = (0..4)
        .map(|_| {
            let wl = rng.random_range(100.0..300.0);
            let dir = rng.random_range(0.0..std::f64::consts::TAU);
            let (s, c) = f64::sin_cos(dir);
            (
                c / wl * std::f64::consts::TAU,
                s / wl * std::f64::consts::TAU,
                rng.random_range(0.0..std::f64::consts::TAU),
                amplitude * rng.random_range(0.3..1.0),
            )
        })
        .collect();
    move |x, y| {
        waves
            .iter()
            .map(|&(kx, ky, ph, a)| a * (kx * x + ky * y + ph).sin())
            .sum()
    }
}

fn smoothstep(a: f64, b: f64, x: f64) -> f64 {
    let t = ((x - a) / (b - a)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

impl RoadScene {
    /// Generates a scene from `rng`.
    pub fn generate(rng: &mut impl Rng) -> Self {
        let kind = if rng.random_bool(0.6) {
            Kind::Street
        } else {
            Kind::Rural
        };
        let road = Road {
            amp: rng.random_range(0.0..if kind == Kind::Street { 15.0 } else { 30.0 }),
            wavelength: rng.random_range(180.0..400.0),
            phase: rng.random_range(0.0..std::f64::consts::TAU),
        };
        let raw = relief(rng, if kind == Kind::Street { 1.5 } else { 5.0 });
        let r2 = road.clone();
        let height = move |x: f64, y: f64| {
            // The road itself climbs at a third of the relief (cuttings and embankments beside it).
            let centre = ROAD_GRADE * raw(x, r2.y(x));
            let w = smoothstep(ROAD_HALF, ROAD_HALF + 10.0, (y - r2.y(x)).abs());
            centre + w * (raw(x, y) - centre)
        };
        let nx = ((EXTENT_X.1 - EXTENT_X.0) as usize) + 1;
        let ny = (2.0 * EXTENT_Y) as usize + 1;
        let terrain = Heightfield::from_fn(EXTENT_X.0, -EXTENT_Y, 1.0, nx, ny, &height);
        let mut prims = Vec::new();
        let mut b = Builder {
            prims: &mut prims,
            terrain: &terrain,
        };
        for side in [-1.0, 1.0] {
            let mut x = EXTENT_X.0;
            while x < EXTENT_X.1 {
                x += match kind {
                    Kind::Street => b.street_lot(rng, &road, x, side),
                    Kind::Rural => b.rural_lot(rng, &road, x, side),
                };
            }
        }
        // Scattered vegetation further away.
        let n_far = if kind == Kind::Street { 60 } else { 120 };
        for _ in 0..n_far {
            let x = rng.random_range(EXTENT_X.0..EXTENT_X.1);
            let lateral =
                rng.random_range(25.0..EXTENT_Y) * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            let (px, py, _) = road.offset(x, lateral);
            b.tree(rng, px, py);
        }
        RoadScene {
            kind,
            scene: Scene::new(terrain, prims, 4.0),
            road,
        }
    }

    /// The vehicle's ground-contact frame at road coordinate `x` (x forward, z up), before
    /// the random roll and pitch of the car.
    pub fn vehicle_pose(&self, x: f64, roll: f64, pitch: f64) -> Isometry3<f64> {
        let y = self.road.y(x);
        let yaw = self.road.dy(x).atan();
        let ds = 0.5;
        let (xa, ya, _) = self.road.offset(x - ds, 0.0);
        let (xb, yb, _) = self.road.offset(x + ds, 0.0);
        let slope = (self.scene.terrain.height(xb, yb) - self.scene.terrain.height(xa, ya))
            / ((xb - xa).hypot(yb - ya));
        let z = self.scene.terrain.height(x, y);
        let rot = UnitQuaternion::from_euler_angles(roll, -slope.atan() + pitch, yaw);
        Isometry3::from_parts(Translation3::new(x, y, z), rot)
    }

    /// The road coordinate `distance` metres of arc length after `x` (before, if negative).
    pub fn advance(&self, x: f64, distance: f64) -> f64 {
        let step = 0.05 * distance.signum();
        let (mut x, mut left) = (x, distance.abs());
        while left > 0.0 {
            let ds = (1.0 + self.road.dy(x).powi(2)).sqrt() * step.abs();
            if ds >= left {
                return x + step * left / ds;
            }
            left -= ds;
            x += step;
        }
        x
    }
}

struct Builder<'a> {
    prims: &'a mut Vec<Prim>,
    terrain: &'a Heightfield,
}

impl Builder<'_> {
    fn ground(&self, x: f64, y: f64) -> f64 {
        self.terrain.height(x, y)
    }

    fn boxed(&mut self, x: f64, y: f64, z0: f64, size: V3, yaw: f64) {
        self.prims.push(Prim::solid(Shape::Box {
            center: V3::new(x, y, z0 + size.z / 2.0),
            half: size / 2.0,
            yaw,
        }));
    }

    fn tree(&mut self, rng: &mut impl Rng, x: f64, y: f64) {
        let g = self.ground(x, y);
        let h = rng.random_range(4.0..14.0);
        let trunk_top = h * rng.random_range(0.35..0.6);
        self.prims.push(Prim::solid(Shape::Cylinder {
            a: V3::new(x, y, g - 0.2),
            b: V3::new(x, y, g + trunk_top),
            radius: rng.random_range(0.12..0.35),
        }));
        let rxy = rng.random_range(1.5..4.0);
        let rz = (h - trunk_top) / 2.0 + 0.5;
        self.prims.push(Prim::porous(
            Shape::Ellipsoid {
                center: V3::new(x, y, g + h - rz),
                radii: V3::new(rxy, rxy * rng.random_range(0.8..1.2), rz),
            },
            0.85,
        ));
    }

    fn bush(&mut self, rng: &mut impl Rng, x: f64, y: f64) {
        let g = self.ground(x, y);
        let r = rng.random_range(0.5..1.5);
        self.prims.push(Prim::porous(
            Shape::Ellipsoid {
                center: V3::new(x, y, g + r * 0.6),
                radii: V3::new(r, r * rng.random_range(0.7..1.6), r * 0.8),
            },
            0.9,
        ));
    }

    fn car(&mut self, rng: &mut impl Rng, x: f64, y: f64, yaw: f64) {
        let g = self.ground(x, y);
        let len = rng.random_range(3.8..4.9);
        let wid = rng.random_range(1.7..1.95);
        self.boxed(
            x,
            y,
            g + 0.3,
            V3::new(len, wid, rng.random_range(0.7..1.0)),
            yaw,
        );
        self.boxed(
            x,
            y,
            g + 1.1,
            V3::new(len * 0.55, wid * 0.9, rng.random_range(0.4..0.6)),
            yaw,
        );
    }

    fn pole(&mut self, rng: &mut impl Rng, x: f64, y: f64, yaw: f64) {
        let g = self.ground(x, y);
        let h = rng.random_range(5.0..9.0);
        self.prims.push(Prim::solid(Shape::Cylinder {
            a: V3::new(x, y, g - 0.2),
            b: V3::new(x, y, g + h),
            radius: rng.random_range(0.08..0.18),
        }));
        if rng.random_bool(0.6) {
            // A lamp arm reaching over the road.
            let (s, c) = yaw.sin_cos();
            let reach = rng.random_range(1.0..2.5);
            self.prims.push(Prim::solid(Shape::Cylinder {
                a: V3::new(x, y, g + h - 0.3),
                b: V3::new(x + c * reach, y + s * reach, g + h - 0.1),
                radius: 0.07,
            }));
        }
    }

    /// A wall or fence from `(x, lateral)` along the road for `length` metres.
    fn wall(&mut self, road: &Road, x: f64, lateral: f64, length: f64, height: f64, fence: bool) {
        let (px, py, yaw) = road.offset(x + length / 2.0, lateral);
        let g = self.ground(px, py);
        if fence {
            // Posts and two rails.
            let n = (length / 2.5).ceil() as usize;
            for k in 0..=n {
                let (qx, qy, _) = road.offset(x + k as f64 * length / n as f64, lateral);
                let gq = self.ground(qx, qy);
                self.prims.push(Prim::solid(Shape::Cylinder {
                    a: V3::new(qx, qy, gq - 0.2),
                    b: V3::new(qx, qy, gq + height),
                    radius: 0.06,
                }));
            }
            for z in [0.45, 0.9] {
                self.boxed(
                    px,
                    py,
                    g + z * height - 0.05,
                    V3::new(length, 0.05, 0.12),
                    yaw,
                );
            }
        } else {
            self.boxed(px, py, g - 0.3, V3::new(length, 0.25, height + 0.3), yaw);
        }
    }

    /// One lot along a street: a building (or a gap) with a wall, cars, a pole, trees.
    /// Returns the lot's length along the road.
    fn street_lot(&mut self, rng: &mut impl Rng, road: &Road, x: f64, side: f64) -> f64 {
        let len = rng.random_range(10.0..28.0);
        if rng.random_bool(0.75) {
            let setback = rng.random_range(7.0..14.0);
            let depth = rng.random_range(8.0..16.0);
            let bl = len * rng.random_range(0.6..0.9);
            let (px, py, yaw) = road.offset(x + len / 2.0, side * (setback + depth / 2.0));
            let g = self.ground(px, py);
            let h = rng.random_range(5.0..18.0);
            self.boxed(px, py, g - 1.0, V3::new(bl, depth, h + 1.0), yaw);
            if rng.random_bool(0.5) {
                // A gable or roof structure.
                self.boxed(
                    px,
                    py,
                    g + h,
                    V3::new(bl * 0.8, depth * 0.5, rng.random_range(1.0..3.0)),
                    yaw,
                );
            }
        }
        if rng.random_bool(0.5) {
            let fence = rng.random_bool(0.4);
            self.wall(
                road,
                x,
                side * rng.random_range(6.0..7.5),
                len,
                rng.random_range(0.8..2.2),
                fence,
            );
        }
        let mut at = x + rng.random_range(0.0..4.0);
        while at < x + len - 4.0 {
            if rng.random_bool(0.45) {
                let (px, py, yaw) = road.offset(at + 2.3, side * rng.random_range(3.6..4.4));
                let jitter = rng.random_range(-0.05..0.05);
                self.car(rng, px, py, yaw + jitter);
            }
            at += rng.random_range(5.0..7.0);
        }
        if rng.random_bool(0.5) {
            let (px, py, yaw) = road.offset(x + rng.random_range(0.0..len), side * 5.6);
            self.pole(rng, px, py, yaw - side * std::f64::consts::FRAC_PI_2);
        }
        for _ in 0..rng.random_range(0..3) {
            let (px, py, _) = road.offset(
                x + rng.random_range(0.0..len),
                side * rng.random_range(6.0..12.0),
            );
            if rng.random_bool(0.6) {
                self.tree(rng, px, py);
            } else {
                self.bush(rng, px, py);
            }
        }
        len
    }

    /// One stretch of a country road: fields with fences, tree rows, a farm building now and
    /// then.
    fn rural_lot(&mut self, rng: &mut impl Rng, road: &Road, x: f64, side: f64) -> f64 {
        let len = rng.random_range(20.0..50.0);
        if rng.random_bool(0.5) {
            self.wall(
                road,
                x,
                side * rng.random_range(6.0..9.0),
                len,
                rng.random_range(1.0..1.5),
                true,
            );
        }
        if rng.random_bool(0.6) {
            let lateral = side * rng.random_range(7.0..12.0);
            let mut at = x + rng.random_range(0.0..6.0);
            while at < x + len {
                let (px, py, _) = road.offset(at, lateral + rng.random_range(-0.5..0.5));
                self.tree(rng, px, py);
                at += rng.random_range(5.0..12.0);
            }
        }
        for _ in 0..rng.random_range(0..4) {
            let (px, py, _) = road.offset(
                x + rng.random_range(0.0..len),
                side * rng.random_range(6.0..30.0),
            );
            self.bush(rng, px, py);
        }
        if rng.random_bool(0.15) {
            let (px, py, yaw) = road.offset(x + len / 2.0, side * rng.random_range(15.0..40.0));
            let g = self.ground(px, py);
            let size = V3::new(
                rng.random_range(8.0..25.0),
                rng.random_range(6.0..15.0),
                rng.random_range(4.0..9.0) + 2.0,
            );
            self.boxed(px, py, g - 2.0, size, yaw + rng.random_range(-0.3..0.3));
        }
        if rng.random_bool(0.2) {
            let (px, py, yaw) = road.offset(x + rng.random_range(0.0..len), side * 4.0);
            self.car(rng, px, py, yaw);
        }
        if rng.random_bool(0.3) {
            let (px, py, yaw) = road.offset(x + rng.random_range(0.0..len), side * 6.0);
            self.pole(rng, px, py, yaw);
        }
        len
    }
}
