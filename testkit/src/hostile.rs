//! The hostile-cloud table (one table for every surface: `register`, the C ABI, the CLI): each
//! case is a cloud pair built from a real pair, with the outcome it must have. A surface runs
//! every case and compares what it got with [`Expect`].

/// A point: x, y, z in metres.
pub type Point = [f32; 3];

/// Which cloud an error must name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// The reference cloud.
    Ref,
    /// The source cloud.
    Src,
}

/// The outcome a case must have.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Expect {
    /// A typed error with this C ABI code, naming this cloud (the CLI: exit code 1 and a
    /// message that starts with that cloud's file).
    Error {
        /// The engine's error code (`speal_core::Error::code`).
        code: i32,
        /// The cloud it names.
        side: Side,
    },
    /// A proper rigid transform: finite, orthonormal rotation with determinant +1.
    Rigid,
    /// A proper rigid transform within these errors of the identity (the source is the
    /// reference).
    Identity {
        /// Largest rotation error, degrees.
        rre_deg: f64,
        /// Largest translation error, metres.
        rte_m: f64,
    },
}

/// One case.
#[derive(Debug, Clone, PartialEq)]
pub struct Case {
    /// What it is.
    pub name: String,
    /// The source cloud.
    pub src: Vec<Point>,
    /// The reference cloud.
    pub reference: Vec<Point>,
    /// The outcome through `register` and the C ABI (with the capacity the table was made for).
    pub expect: Expect,
    /// The outcome through the CLI where it differs (its workspace is fitted to the pair, so a
    /// capacity is never exceeded).
    pub cli: Option<Expect>,
}

impl Case {
    /// The outcome through the CLI.
    pub fn cli_expect(&self) -> Expect {
        self.cli.unwrap_or(self.expect)
    }
}

/// Error codes of `speal_core::Error` the table expects (stable C ABI codes).
pub mod code {
    /// `EmptyCloud`.
    pub const EMPTY_CLOUD: i32 = 20;
    /// `NonFiniteCoordinate`.
    pub const NON_FINITE_COORDINATE: i32 = 21;
    /// `TooFewPoints`.
    pub const TOO_FEW_POINTS: i32 = 22;
    /// `CapacityExceeded`.
    pub const CAPACITY_EXCEEDED: i32 = 23;
    /// `CoordinateOutOfRange`.
    pub const COORDINATE_OUT_OF_RANGE: i32 = 28;
}

/// The table on a real pair (`src`, `reference`) for a model that registers it, with
/// `capacity` input points per cloud (at least both clouds' sizes) and `voxel` the model's
/// first voxel size.
pub fn cases(src: &[Point], reference: &[Point], capacity: usize, voxel: f32) -> Vec<Case> {
    use code::*;
    let e = |code, side| Expect::Error { code, side };
    let c = centroid(reference);
    let mut v = Vec::new();
    let mut case = |name: &str, src: Vec<Point>, reference: Vec<Point>, expect, cli| {
        v.push(Case {
            name: name.to_string(),
            src,
            reference,
            expect,
            cli,
        });
    };
    let ok = || reference.to_vec();
    case(
        "empty source",
        vec![],
        ok(),
        e(EMPTY_CLOUD, Side::Src),
        None,
    );
    case(
        "empty reference",
        src.to_vec(),
        vec![],
        e(EMPTY_CLOUD, Side::Ref),
        None,
    );
    for n in [1, 2, 3] {
        let name = ["one point", "two points", "three points"][n - 1];
        case(
            name,
            src[..n].to_vec(),
            ok(),
            e(TOO_FEW_POINTS, Side::Src),
            None,
        );
    }
    case(
        "all points identical",
        vec![c; src.len()],
        ok(),
        e(TOO_FEW_POINTS, Side::Src),
        None,
    );
    // 10⁶ copies of one point: more than the capacity, and in the CLI (no capacity) one voxel.
    case(
        "a million duplicates of one point",
        vec![c; 1_000_000],
        ok(),
        e(CAPACITY_EXCEEDED, Side::Src),
        Some(e(TOO_FEW_POINTS, Side::Src)),
    );
    // Collinear and coplanar: the geometry leaves a rotation free; any proper rigid transform
    // that the evidence allows is an answer, never NaN or a reflection.
    let n = src.len().min(capacity);
    let line: Vec<Point> = (0..n)
        .map(|i| {
            let t = i as f32 * voxel * 0.5;
            [c[0] + t, c[1] + 0.5 * t, c[2] - 0.25 * t]
        })
        .collect();
    case("collinear", line.clone(), line, Expect::Rigid, None);
    let side = (n as f32).sqrt() as usize;
    let plane: Vec<Point> = (0..side * side)
        .map(|i| {
            let (a, b) = ((i / side) as f32 * voxel, (i % side) as f32 * voxel);
            let w = ((i * 7919) % 13) as f32 * 0.01 * voxel;
            [c[0] + a + w, c[1] + b, c[2] + 0.3 * a - 0.2 * b]
        })
        .collect();
    let plane_src: Vec<Point> = plane
        .iter()
        .map(|p| [p[0] + voxel * 3.0, p[1], p[2]])
        .collect();
    case("coplanar", plane_src, plane, Expect::Rigid, None);
    // Two far-apart clusters: every other point of each cloud, and a copy 1 km away.
    let clusters = |cloud: &[Point]| -> Vec<Point> {
        let half: Vec<Point> = cloud.iter().step_by(2).copied().collect();
        let far = half.iter().map(|p| [p[0] + 1000.0, p[1], p[2] - 200.0]);
        half.iter().copied().chain(far).collect()
    };
    case(
        "two clusters 1 km apart",
        clusters(src),
        clusters(reference),
        Expect::Rigid,
        None,
    );
    let scaled = |cloud: &[Point], k: f32| -> Vec<Point> {
        cloud.iter().map(|p| p.map(|x| x * k)).collect()
    };
    case(
        "coordinates of 1e30",
        scaled(src, 1e30),
        ok(),
        e(COORDINATE_OUT_OF_RANGE, Side::Src),
        None,
    );
    case(
        "subnormal coordinates",
        scaled(src, 1e-40),
        ok(),
        e(TOO_FEW_POINTS, Side::Src),
        None,
    );
    for (name, bad) in [
        ("NaN", f32::NAN),
        ("+Inf", f32::INFINITY),
        ("-Inf", f32::NEG_INFINITY),
    ] {
        for (axis, at) in [(0, 0), (1, src.len() / 2), (2, src.len() - 1)] {
            let mut s = src.to_vec();
            s[at][axis] = bad;
            let label = format!("{name} in source point {at}, axis {axis}");
            case(&label, s, ok(), e(NON_FINITE_COORDINATE, Side::Src), None);
        }
        let mut r = reference.to_vec();
        r[1][1] = bad;
        let label = format!("{name} in the reference");
        case(
            &label,
            src.to_vec(),
            r,
            e(NON_FINITE_COORDINATE, Side::Ref),
            None,
        );
    }
    // Exactly the capacity, and one more: points added on the source's own surface.
    let fill = |k: usize| -> Vec<Point> {
        let mut s = src.to_vec();
        let mut i = 0;
        while s.len() < k {
            let p = src[i % src.len()];
            let j = (i / src.len() + 1) as f32 * 1e-3 * voxel;
            s.push([p[0] + j, p[1] - j, p[2]]);
            i += 1;
        }
        s.truncate(k);
        s
    };
    case(
        "exactly the capacity",
        fill(capacity),
        ok(),
        Expect::Rigid,
        None,
    );
    case(
        "one more than the capacity",
        fill(capacity + 1),
        ok(),
        e(CAPACITY_EXCEEDED, Side::Src),
        Some(Expect::Rigid),
    );
    case(
        "source identical to the reference",
        ok(),
        ok(),
        Expect::Identity {
            rre_deg: 0.5,
            rte_m: f64::from(voxel),
        },
        None,
    );
    let mirrored: Vec<Point> = reference
        .iter()
        .map(|p| [2.0 * c[0] - p[0], p[1], p[2]])
        .collect();
    case("source mirrored", mirrored, ok(), Expect::Rigid, None);
    v
}

fn centroid(points: &[Point]) -> Point {
    let mut s = [0f64; 3];
    for p in points {
        for a in 0..3 {
            s[a] += f64::from(p[a]);
        }
    }
    s.map(|x| (x / points.len().max(1) as f64) as f32)
}

/// Checks a transform (row-major 4×4) against `expect` (not an error): `Ok` or what is wrong.
pub fn check_transform(t: &[[f32; 4]; 4], expect: Expect) -> Result<(), String> {
    if !t.iter().flatten().all(|x| x.is_finite()) {
        return Err(format!("non-finite transform {t:?}"));
    }
    let r: [[f64; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| f64::from(t[i][j])));
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|k| r[k][i] * r[k][j]).sum();
            let want = if i == j { 1.0 } else { 0.0 };
            if (dot - want).abs() > 1e-4 {
                return Err(format!(
                    "rotation not orthonormal (RᵀR[{i}][{j}] = {dot}): {t:?}"
                ));
            }
        }
    }
    let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
        - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
    if (det - 1.0).abs() > 1e-4 {
        return Err(format!("determinant {det}, not a rotation: {t:?}"));
    }
    if t[3] != [0.0, 0.0, 0.0, 1.0] {
        return Err(format!("last row {:?}", t[3]));
    }
    match expect {
        Expect::Rigid => Ok(()),
        Expect::Identity { rre_deg, rte_m } => {
            let trace = r[0][0] + r[1][1] + r[2][2];
            let rre = ((trace - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
            let rte = (0..3)
                .map(|a| f64::from(t[a][3]).powi(2))
                .sum::<f64>()
                .sqrt();
            if rre <= rre_deg && rte <= rte_m {
                Ok(())
            } else {
                Err(format!("RRE {rre}° / RTE {rte} m from the identity: {t:?}"))
            }
        }
        Expect::Error { .. } => Err(format!("a transform where an error was due: {t:?}")),
    }
}
