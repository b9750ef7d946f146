//! Ray casting against analytic primitives (yawed boxes, finite cylinders of any axis,
//! axis-aligned ellipsoids) and a bilinear heightfield, with a uniform grid over the ground
//! plane so that a ray only tests the primitives of the cells it crosses.
//!
//! Porous primitives (foliage) stop a ray with probability `opacity`; the draw is a hash of
//! the ray's key and the primitive's index, so a ray sees the same answer in every cell the
//! primitive covers and the result does not depend on the order of evaluation.

use nalgebra::{Vector2, Vector3};

/// A point or direction.
pub type V3 = Vector3<f64>;

/// Hits closer than this along the ray are ignored (the sensor's own surface).
const T_EPS: f64 = 1e-4;

/// An analytic surface.
#[derive(Debug, Clone, Copy)]
pub enum Shape {
    /// A box with edges `2·half`, rotated by `yaw` (radians) about the vertical through
    /// `center`.
    Box {
        /// Centre.
        center: V3,
        /// Half extents along the box's own axes.
        half: V3,
        /// Rotation about z.
        yaw: f64,
    },
    /// A solid cylinder with end caps from `a` to `b`.
    Cylinder {
        /// One end of the axis.
        a: V3,
        /// The other end.
        b: V3,
        /// Radius.
        radius: f64,
    },
    /// An axis-aligned ellipsoid.
    Ellipsoid {
        /// Centre.
        center: V3,
        /// Semi-axes along x, y, z.
        radii: V3,
    },
}

/// A primitive of a scene: a shape and how opaque it is (1 for solid surfaces).
#[derive(Debug, Clone, Copy)]
pub struct Prim {
    /// The surface.
    pub shape: Shape,
    /// Probability that a ray crossing the shape returns from it.
    pub opacity: f64,
}

impl Prim {
    /// A solid primitive.
    pub fn solid(shape: Shape) -> Self {
        Prim {
            shape,
            opacity: 1.0,
        }
    }

    /// A porous primitive (foliage, undergrowth).
    pub fn porous(shape: Shape, opacity: f64) -> Self {
        Prim { shape, opacity }
    }
}

impl Shape {
    /// Ground-plane bounding box `(min, max)` of the shape.
    fn xy_bounds(&self) -> (Vector2<f64>, Vector2<f64>) {
        match *self {
            Shape::Box { center, half, yaw } => {
                let (s, c) = yaw.sin_cos();
                let ex = (c * half.x).abs() + (s * half.y).abs();
                let ey = (s * half.x).abs() + (c * half.y).abs();
                let e = Vector2::new(ex, ey);
                (center.xy() - e, center.xy() + e)
            }
            Shape::Cylinder { a, b, radius } => {
                let r = Vector2::repeat(radius);
                (a.xy().inf(&b.xy()) - r, a.xy().sup(&b.xy()) + r)
            }
            Shape::Ellipsoid { center, radii } => {
                (center.xy() - radii.xy(), center.xy() + radii.xy())
            }
        }
    }

    /// Smallest `t > T_EPS` with `o + t d` on the surface.
    pub fn intersect(&self, o: &V3, d: &V3) -> Option<f64> {
        match *self {
            Shape::Box { center, half, yaw } => {
                let (s, c) = yaw.sin_cos();
                let rel = o - center;
                let lo = V3::new(c * rel.x + s * rel.y, -s * rel.x + c * rel.y, rel.z);
                let ld = V3::new(c * d.x + s * d.y, -s * d.x + c * d.y, d.z);
                let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
                for i in 0..3 {
                    if ld[i].abs() < 1e-12 {
                        if lo[i].abs() > half[i] {
                            return None;
                        }
                    } else {
                        let a = (-half[i] - lo[i]) / ld[i];
                        let b = (half[i] - lo[i]) / ld[i];
                        t0 = t0.max(a.min(b));
                        t1 = t1.min(a.max(b));
                    }
                }
                first_positive(t0, t1)
            }
            Shape::Cylinder { a, b, radius } => {
                let axis = b - a;
                let h = axis.norm();
                let u = axis / h;
                let w = o - a;
                let (du, wu) = (d.dot(&u), w.dot(&u));
                let dp = d - du * u;
                let wp = w - wu * u;
                let qa = dp.norm_squared();
                let mut best = f64::INFINITY;
                if qa > 1e-14 {
                    let qb = 2.0 * dp.dot(&wp);
                    let qc = wp.norm_squared() - radius * radius;
                    let disc = qb * qb - 4.0 * qa * qc;
                    if disc >= 0.0 {
                        let sq = disc.sqrt();
                        for t in [(-qb - sq) / (2.0 * qa), (-qb + sq) / (2.0 * qa)] {
                            let s = wu + t * du;
                            if t > T_EPS && (0.0..=h).contains(&s) && t < best {
                                best = t;
                            }
                        }
                    }
                }
                if du.abs() > 1e-12 {
                    for s in [0.0, h] {
                        let t = (s - wu) / du;
                        if t > T_EPS && t < best && (wp + t * dp).norm_squared() <= radius * radius
                        {
                            best = t;
                        }
                    }
                }
                best.is_finite().then_some(best)
            }
            Shape::Ellipsoid { center, radii } => {
                let lo = (o - center).component_div(&radii);
                let ld = d.component_div(&radii);
                let qa = ld.norm_squared();
                let qb = 2.0 * lo.dot(&ld);
                let qc = lo.norm_squared() - 1.0;
                let disc = qb * qb - 4.0 * qa * qc;
                if disc < 0.0 {
                    return None;
                }
                let sq = disc.sqrt();
                first_positive((-qb - sq) / (2.0 * qa), (-qb + sq) / (2.0 * qa))
            }
        }
    }
}

fn first_positive(t0: f64, t1: f64) -> Option<f64> {
    if t0 > t1 {
        None
    } else if t0 > T_EPS {
        Some(t0)
    } else if t1 > T_EPS {
        Some(t1)
    } else {
        None
    }
}

/// Terrain: heights on a regular grid, bilinear in between.
#[derive(Debug, Clone)]
pub struct Heightfield {
    x0: f64,
    y0: f64,
    cell: f64,
    nx: usize,
    ny: usize,
    h: Vec<f64>,
    /// Bound on |∇h| (the largest height step between grid neighbours over the cell size,
    /// times √2), for safe steps in [`Heightfield::intersect`].
    lipschitz: f64,
    h_max: f64,
}

impl Heightfield {
    /// Samples `f` on `nx × ny` nodes from `(x0, y0)` with spacing `cell`.
    pub fn from_fn(
        x0: f64,
        y0: f64,
        cell: f64,
        nx: usize,
        ny: usize,
        f: impl Fn(f64, f64) -> f64,
    ) -> Self {
        let mut h = Vec::with_capacity(nx * ny);
        for j in 0..ny {
            for i in 0..nx {
                h.push(f(x0 + i as f64 * cell, y0 + j as f64 * cell));
            }
        }
        let mut step: f64 = 0.0;
        for j in 0..ny {
            for i in 0..nx {
                let v = h[j * nx + i];
                if i + 1 < nx {
                    step = step.max((h[j * nx + i + 1] - v).abs());
                }
                if j + 1 < ny {
                    step = step.max((h[(j + 1) * nx + i] - v).abs());
                }
            }
        }
        let h_max = h.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        Heightfield {
            x0,
            y0,
            cell,
            nx,
            ny,
            h,
            lipschitz: step / cell * std::f64::consts::SQRT_2,
            h_max,
        }
    }

    /// The height at `(x, y)`, clamped to the grid.
    pub fn height(&self, x: f64, y: f64) -> f64 {
        let fx = ((x - self.x0) / self.cell).clamp(0.0, (self.nx - 1) as f64);
        let fy = ((y - self.y0) / self.cell).clamp(0.0, (self.ny - 1) as f64);
        let i = (fx as usize).min(self.nx - 2);
        let j = (fy as usize).min(self.ny - 2);
        let (u, v) = (fx - i as f64, fy - j as f64);
        let at = |i: usize, j: usize| self.h[j * self.nx + i];
        (1.0 - v) * ((1.0 - u) * at(i, j) + u * at(i + 1, j))
            + v * ((1.0 - u) * at(i, j + 1) + u * at(i + 1, j + 1))
    }

    fn inside(&self, x: f64, y: f64) -> bool {
        let x1 = self.x0 + (self.nx - 1) as f64 * self.cell;
        let y1 = self.y0 + (self.ny - 1) as f64 * self.cell;
        (self.x0..=x1).contains(&x) && (self.y0..=y1).contains(&y)
    }

    /// First crossing of the ray with the terrain before `t_end` (sphere tracing with the
    /// Lipschitz bound, then bisection).
    pub fn intersect(&self, o: &V3, d: &V3, t_end: f64) -> Option<f64> {
        let horizontal = d.xy().norm();
        let rate = (-d.z).max(0.0) + self.lipschitz * horizontal;
        if rate < 1e-12 {
            return None;
        }
        let mut t = if o.z > self.h_max {
            if d.z >= 0.0 {
                return None;
            }
            (o.z - self.h_max) / -d.z
        } else {
            0.0
        };
        let mut prev = t;
        for _ in 0..400 {
            if t > t_end {
                return None;
            }
            let p = o + t * d;
            if !self.inside(p.x, p.y) {
                return None;
            }
            let gap = p.z - self.height(p.x, p.y);
            if gap <= 0.0 {
                let (mut a, mut b) = (prev, t);
                for _ in 0..30 {
                    let m = 0.5 * (a + b);
                    let q = o + m * d;
                    if q.z - self.height(q.x, q.y) > 0.0 {
                        a = m;
                    } else {
                        b = m;
                    }
                }
                return Some(0.5 * (a + b)).filter(|&t| t > T_EPS && t <= t_end);
            }
            if p.z > self.h_max && d.z >= 0.0 {
                return None;
            }
            prev = t;
            t += (gap / rate).max(0.02);
        }
        None
    }
}

/// A scene: terrain and primitives, with a uniform ground-plane grid over the primitives.
#[derive(Debug, Clone)]
pub struct Scene {
    /// The terrain.
    pub terrain: Heightfield,
    prims: Vec<Prim>,
    origin: Vector2<f64>,
    cell: f64,
    nx: usize,
    ny: usize,
    /// CSR: primitives of cell `c` are `items[starts[c]..starts[c + 1]]`.
    starts: Vec<u32>,
    items: Vec<u32>,
}

/// splitmix64 finaliser: a well-mixed hash of a 64-bit value.
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Scene {
    /// Builds the grid (cells of `cell` metres) over the primitives.
    pub fn new(terrain: Heightfield, prims: Vec<Prim>, cell: f64) -> Self {
        let mut lo = Vector2::repeat(f64::INFINITY);
        let mut hi = Vector2::repeat(f64::NEG_INFINITY);
        let bounds: Vec<_> = prims.iter().map(|p| p.shape.xy_bounds()).collect();
        for (a, b) in &bounds {
            lo = lo.inf(a);
            hi = hi.sup(b);
        }
        if prims.is_empty() {
            lo = Vector2::zeros();
            hi = Vector2::repeat(cell);
        }
        let nx = (((hi.x - lo.x) / cell).ceil() as usize).max(1);
        let ny = (((hi.y - lo.y) / cell).ceil() as usize).max(1);
        let cell_of =
            |v: f64, o: f64, n: usize| (((v - o) / cell).floor().max(0.0) as usize).min(n - 1);
        let mut counts = vec![0u32; nx * ny + 1];
        let ranges: Vec<_> = bounds
            .iter()
            .map(|(a, b)| {
                (
                    cell_of(a.x, lo.x, nx),
                    cell_of(b.x, lo.x, nx),
                    cell_of(a.y, lo.y, ny),
                    cell_of(b.y, lo.y, ny),
                )
            })
            .collect();
        for &(i0, i1, j0, j1) in &ranges {
            for j in j0..=j1 {
                for i in i0..=i1 {
                    counts[j * nx + i + 1] += 1;
                }
            }
        }
        for c in 1..counts.len() {
            counts[c] += counts[c - 1];
        }
        let mut fill = counts.clone();
        let mut items = vec![0u32; counts[nx * ny] as usize];
        for (k, &(i0, i1, j0, j1)) in ranges.iter().enumerate() {
            for j in j0..=j1 {
                for i in i0..=i1 {
                    let c = j * nx + i;
                    items[fill[c] as usize] = k as u32;
                    fill[c] += 1;
                }
            }
        }
        Scene {
            terrain,
            prims,
            origin: lo,
            cell,
            nx,
            ny,
            starts: counts,
            items,
        }
    }

    /// Number of primitives.
    pub fn len(&self) -> usize {
        self.prims.len()
    }

    /// Whether the scene has no primitives (terrain only).
    pub fn is_empty(&self) -> bool {
        self.prims.is_empty()
    }

    /// Distance along the unit direction `d` from `o` to the first return before `t_max`;
    /// `key` identifies the ray for the porous primitives' draws.
    pub fn cast(&self, o: &V3, d: &V3, t_max: f64, key: u64) -> Option<f64> {
        let best = self.cast_prims(o, d, t_max, key);
        let limit = best.unwrap_or(t_max);
        match self.terrain.intersect(o, d, limit) {
            Some(t) => Some(t),
            None => best,
        }
    }

    fn test_cell(&self, c: usize, o: &V3, d: &V3, key: u64, best: &mut f64) {
        for &k in &self.items[self.starts[c] as usize..self.starts[c + 1] as usize] {
            let p = &self.prims[k as usize];
            let stops = |t: f64| {
                t < *best
                    && (p.opacity >= 1.0 || unit(mix64(key ^ mix64(u64::from(k)))) < p.opacity)
            };
            if let Some(t) = p.shape.intersect(o, d).filter(|&t| stops(t)) {
                *best = t;
            }
        }
    }

    fn cast_prims(&self, o: &V3, d: &V3, t_max: f64, key: u64) -> Option<f64> {
        // Clip the ray's ground-plane projection to the grid, then walk its cells (2-D DDA).
        let size = Vector2::new(self.nx as f64, self.ny as f64) * self.cell;
        let (mut t0, mut t1) = (0.0f64, t_max);
        for i in 0..2 {
            let (oi, di) = (o[i] - self.origin[i], d[i]);
            if di.abs() < 1e-12 {
                if oi < 0.0 || oi > size[i] {
                    return None;
                }
            } else {
                let a = -oi / di;
                let b = (size[i] - oi) / di;
                t0 = t0.max(a.min(b));
                t1 = t1.min(a.max(b));
            }
        }
        if t0 > t1 {
            return None;
        }
        let p = o + t0 * d;
        let mut i =
            (((p.x - self.origin.x) / self.cell).floor().max(0.0) as usize).min(self.nx - 1);
        let mut j =
            (((p.y - self.origin.y) / self.cell).floor().max(0.0) as usize).min(self.ny - 1);
        let step = |di: f64| if di > 0.0 { 1isize } else { -1 };
        let next = |idx: usize, oi: f64, di: f64| -> (f64, f64) {
            if di.abs() < 1e-12 {
                return (f64::INFINITY, f64::INFINITY);
            }
            let edge = if di > 0.0 { idx + 1 } else { idx } as f64 * self.cell;
            ((edge - oi) / di, self.cell / di.abs())
        };
        let (mut tx, dtx) = next(i, o.x - self.origin.x, d.x);
        let (mut ty, dty) = next(j, o.y - self.origin.y, d.y);
        let (sx, sy) = (step(d.x), step(d.y));
        let mut best = f64::INFINITY;
        loop {
            self.test_cell(j * self.nx + i, o, d, key, &mut best);
            let exit = tx.min(ty);
            if best <= exit || exit > t1 {
                break;
            }
            if tx < ty {
                let n = i as isize + sx;
                if n < 0 || n >= self.nx as isize {
                    break;
                }
                i = n as usize;
                tx += dtx;
            } else {
                let n = j as isize + sy;
                if n < 0 || n >= self.ny as isize {
                    break;
                }
                j = n as usize;
                ty += dty;
            }
        }
        (best <= t_max).then_some(best)
    }
}

/// A hash mapped to `[0, 1)`.
pub fn unit(h: u64) -> f64 {
    (h >> 11) as f64 / (1u64 << 53) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat() -> Heightfield {
        Heightfield::from_fn(-50.0, -50.0, 1.0, 101, 101, |_, _| 0.0)
    }

    #[test]
    fn shapes_hit_where_computed_by_hand() {
        let o = V3::new(0.0, 0.0, 1.0);
        let x = V3::x();
        let b = Shape::Box {
            center: V3::new(10.0, 0.0, 1.0),
            half: V3::new(1.0, 2.0, 1.0),
            yaw: 0.0,
        };
        assert!((b.intersect(&o, &x).unwrap() - 9.0).abs() < 1e-9);
        // Rotated by 45°: the corner points at the sensor, at 10 − √2.
        let b45 = Shape::Box {
            center: V3::new(10.0, 0.0, 1.0),
            half: V3::new(1.0, 1.0, 1.0),
            yaw: std::f64::consts::FRAC_PI_4,
        };
        assert!((b45.intersect(&o, &x).unwrap() - (10.0 - 2f64.sqrt())).abs() < 1e-9);
        let c = Shape::Cylinder {
            a: V3::new(5.0, 0.0, 0.0),
            b: V3::new(5.0, 0.0, 3.0),
            radius: 0.5,
        };
        assert!((c.intersect(&o, &x).unwrap() - 4.5).abs() < 1e-9);
        assert!(c.intersect(&V3::new(0.0, 0.0, 4.0), &x).is_none());
        // Straight down onto the cap.
        let down = -V3::z();
        assert!((c.intersect(&V3::new(5.2, 0.0, 10.0), &down).unwrap() - 7.0).abs() < 1e-9);
        let e = Shape::Ellipsoid {
            center: V3::new(0.0, 8.0, 1.0),
            radii: V3::new(1.0, 3.0, 1.0),
        };
        assert!((e.intersect(&o, &V3::y()).unwrap() - 5.0).abs() < 1e-9);
    }

    #[test]
    fn terrain_and_grid_find_the_nearest_surface() {
        let slope = Heightfield::from_fn(-50.0, -50.0, 1.0, 101, 101, |x, _| 0.1 * x);
        // From (0, 0, 2) straight down: the slope is at 0 there.
        let t = slope
            .intersect(&V3::new(0.0, 0.0, 2.0), &(-V3::z()), 100.0)
            .unwrap();
        assert!((t - 2.0).abs() < 1e-6, "{t}");
        // Horizontal ray along +x at z = 2 meets z = 0.1 x at x = 20.
        let t = slope
            .intersect(&V3::new(0.0, 0.0, 2.0), &V3::x(), 100.0)
            .unwrap();
        assert!((t - 20.0).abs() < 1e-4, "{t}");
        let prims: Vec<_> = (0..20)
            .map(|k| {
                Prim::solid(Shape::Cylinder {
                    a: V3::new(-40.0 + 4.0 * k as f64, 3.0, 0.0),
                    b: V3::new(-40.0 + 4.0 * k as f64, 3.0, 5.0),
                    radius: 0.3,
                })
            })
            .collect();
        let scene = Scene::new(flat(), prims, 4.0);
        let o = V3::new(-45.0, 3.0, 1.0);
        assert!((scene.cast(&o, &V3::x(), 100.0, 0).unwrap() - 4.7).abs() < 1e-9);
        let back = V3::new(45.0, 3.0, 1.0);
        assert!((scene.cast(&back, &(-V3::x()), 100.0, 0).unwrap() - (45.0 - 36.3)).abs() < 1e-9);
        // Downwards at 45° in y: the ground at t = √2.
        let d = V3::new(0.0, 1.0, -1.0).normalize();
        let t = scene
            .cast(&V3::new(-10.0, -20.0, 1.0), &d, 100.0, 0)
            .unwrap();
        assert!((t - 2f64.sqrt()).abs() < 1e-6, "{t}");
        assert!(
            scene
                .cast(&V3::new(0.0, 0.0, 1.0), &V3::z(), 100.0, 0)
                .is_none()
        );
    }
}
