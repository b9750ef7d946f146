//! Properties of the core pyramid against brute-force references that use the same f32
//! formulas (facts §1.5–1.6), so ties and voxel boundaries behave identically:
//! grid subsampling equals a grouping by index triple, radius tables equal an O(N²) search
//! ordered by (d², index), and the build reports every bad input with its typed error.

use std::collections::BTreeMap;

use proptest::prelude::*;
use speal_core::ModelConfig;
use speal_core::error::{CloudId, Error, Resource, Shortage};
use speal_core::input::Point;
use speal_core::pyramid::grid::voxelize;
use speal_core::pyramid::radius::{RadiusScratch, radius_table};
use speal_core::pyramid::{self, Level, PyramidView};
use speal_core::workspace::{Capacity, Carver};

// ---------------------------------------------------------------------------------------------
// References

/// Grid subsampling by the facts' formulas, grouped by index triple, ordered (iz, iy, ix).
fn ref_grid(cloud: &[Point], v: f32) -> Vec<Point> {
    let mut mn = [f32::INFINITY; 3];
    for p in cloud {
        for a in 0..3 {
            mn[a] = mn[a].min(p[a]);
        }
    }
    let inv = (1.0f64 / v as f64) as f32;
    let origin = mn.map(|m| (m * inv).floor() * v);
    let mut groups: BTreeMap<(i64, i64, i64), Vec<Point>> = BTreeMap::new();
    for p in cloud {
        let i = [0, 1, 2].map(|a| ((p[a] - origin[a]) / v).floor() as i64);
        groups.entry((i[2], i[1], i[0])).or_default().push(*p);
    }
    groups
        .values()
        .map(|pts| {
            let mut s = [0.0f32; 3];
            for p in pts {
                for a in 0..3 {
                    s[a] += p[a];
                }
            }
            let k = (1.0f64 / pts.len() as f64) as f32;
            s.map(|x| x * k)
        })
        .collect()
}

fn d2(a: &Point, b: &Point) -> f32 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    dx * dx + dy * dy + dz * dz
}

/// A radius table by brute force: (indices, width, pad).
fn ref_table(
    q: &[Point],
    q_ref: usize,
    s: &[Point],
    s_ref: usize,
    r: f32,
    limit: usize,
) -> (Vec<u32>, usize, u32) {
    let r2 = r * r;
    let m = s.len() as u32;
    let rows: Vec<Vec<u32>> = q
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let range = if i < q_ref { 0..s_ref } else { s_ref..s.len() };
            let mut hits: Vec<(u32, u32)> = range
                .filter_map(|j| {
                    let d = d2(p, &s[j]);
                    (d < r2).then_some((d.to_bits(), j as u32))
                })
                .collect();
            hits.sort_unstable();
            hits.into_iter().map(|(_, j)| j).collect()
        })
        .collect();
    let width = rows.iter().map(Vec::len).max().unwrap_or(0).min(limit);
    let mut out = Vec::with_capacity(rows.len() * width);
    for row in rows {
        for c in 0..width {
            out.push(row.get(c).copied().unwrap_or(m));
        }
    }
    (out, width, m)
}

// ---------------------------------------------------------------------------------------------
// Helpers

/// A zeroed byte buffer with an 8-aligned window of `n` bytes at the returned offset.
fn aligned(n: usize) -> (Vec<u8>, usize) {
    let buf = vec![0u8; n + 8];
    let off = buf.as_ptr().align_offset(8);
    (buf, off)
}

fn table_of(q: Level, s: Level, r: f32, limit: usize) -> (Vec<u32>, usize, u32) {
    let n = q.points.len().max(s.points.len());
    let (mut a, mut b, mut c, mut d) = (
        vec![0u64; n],
        vec![[0.0f32; 3]; n],
        vec![0; n],
        vec![0; 2 * limit],
    );
    let mut scratch = RadiusScratch {
        supports: &mut a,
        points: &mut b,
        queries: &mut c,
        candidates: &mut d,
    };
    let mut out = vec![0u32; q.points.len() * limit];
    let t = radius_table(q, s, r, limit, &mut out, &mut scratch).unwrap();
    (t.indices.iter().collect::<Vec<u32>>(), t.width, t.pad)
}

/// A small 3DMatch-layout configuration at a coarse scale: voxel 0.5, radius 1.25, patch
/// size `k`, the given limits.
fn small_config(k: u16, limits: [u16; 4]) -> ModelConfig {
    let mut c = speal_core::Preset::GeoTransformer3DMatchSmall.config();
    c.backbone.init_voxel_size = 0.5;
    c.backbone.init_radius = c.backbone.base_radius * 0.5;
    c.backbone.init_sigma = c.backbone.base_sigma * 0.5;
    c.backbone.neighbor_limits = [limits[0], limits[1], limits[2], limits[3], 0, 0, 0, 0];
    c.matching.num_points_in_patch = k;
    c.validate().unwrap();
    c
}

/// Runs the build in a freshly planned arena; on success also checks that it took exactly
/// the pyramid's planned regions and returns the view's contents.
fn run_build(
    config: &ModelConfig,
    cap: &Capacity,
    r: &[Point],
    s: &[Point],
) -> Result<Owned, Error> {
    let end = pyramid::build::bytes(config, cap);
    let (mut buf, off) = aligned(end);
    let mut carver = Carver::new(&mut buf[off..off + end]).unwrap();
    let view = pyramid::build(config, cap, &mut carver, r, s)?;
    assert_eq!(
        carver.offset(),
        end,
        "the pyramid takes exactly its planned regions"
    );
    Ok(Owned::from(&view))
}

type OwnedTable = (Vec<u32>, usize, u32);

/// An owned copy of a pyramid view.
#[derive(Debug)]
struct Owned {
    levels: Vec<(Vec<Point>, usize)>,
    neighbors: Vec<OwnedTable>,
    subsampling: Vec<OwnedTable>,
    upsampling: Vec<OwnedTable>,
}

impl Owned {
    fn from(v: &PyramidView) -> Owned {
        let t = |t: &speal_core::pyramid::Table| {
            (t.indices.iter().collect::<Vec<u32>>(), t.width, t.pad)
        };
        Owned {
            levels: v
                .levels
                .iter()
                .map(|l| (l.points.to_vec(), l.n_ref))
                .collect(),
            neighbors: v.neighbors.iter().map(t).collect(),
            subsampling: v.subsampling.iter().map(t).collect(),
            upsampling: v.upsampling.iter().map(t).collect(),
        }
    }
}

/// The reference cascade of levels: stacked points and ref counts.
fn ref_levels(config: &ModelConfig, r: &[Point], s: &[Point]) -> Vec<(Vec<Point>, usize)> {
    let mut levels = vec![([r, s].concat(), r.len())];
    let (mut a, mut b) = (r.to_vec(), s.to_vec());
    for l in 1..config.num_stages() {
        a = ref_grid(&a, config.voxel_size(l));
        b = ref_grid(&b, config.voxel_size(l));
        levels.push(([a.as_slice(), b.as_slice()].concat(), a.len()));
    }
    levels
}

/// The outcome the build must have, from the reference level counts (checks in build order).
fn expected_error(
    config: &ModelConfig,
    cap: &Capacity,
    levels: &[(Vec<Point>, usize)],
) -> Option<Error> {
    let l = config.num_stages();
    let k = config.matching.num_points_in_patch as u32;
    let superpoints = config.transformer.angle_k as u32 + 1;
    for (s, (pts, n_ref)) in levels.iter().enumerate().skip(1) {
        let counts = [(CloudId::Ref, *n_ref), (CloudId::Src, pts.len() - n_ref)];
        for &(_, n) in &counts {
            if n as u32 > cap.level(s) {
                return Some(Error::CapacityExceeded {
                    what: Resource::LevelPoints(s as u8),
                    needed: n as u64,
                    capacity: cap.level(s) as u64,
                });
            }
        }
        let need = if s == 1 {
            Some((Shortage::FinePoints, k))
        } else if s == l - 1 {
            Some((Shortage::Superpoints, superpoints))
        } else {
            None
        };
        if let Some((what, needed)) = need {
            for (cloud, n) in counts {
                if (n as u32) < needed {
                    return Some(Error::TooFewPoints {
                        cloud,
                        what,
                        needed,
                        found: n as u32,
                    });
                }
            }
        }
    }
    None
}

// ---------------------------------------------------------------------------------------------
// Strategies

/// A cloud mixing lattice points (many exact distance ties) and arbitrary floats.
fn arb_cloud(n: std::ops::RangeInclusive<usize>, extent: f32) -> impl Strategy<Value = Vec<Point>> {
    let lattice = (-40i32..40, -40i32..40, -8i32..8)
        .prop_map(|(x, y, z)| [x as f32 * 0.25, y as f32 * 0.25, z as f32 * 0.25]);
    let float = (
        -extent..extent,
        -extent..extent,
        -extent / 4.0..extent / 4.0,
    )
        .prop_map(|(x, y, z)| [x, y, z]);
    prop::collection::vec(prop_oneof![lattice, float], n)
}

/// Lattice cells with jitter kept 10 % away from every voxel face: membership is unambiguous.
fn arb_jittered(
    n: std::ops::RangeInclusive<usize>,
) -> impl Strategy<Value = Vec<([i32; 3], Point)>> {
    prop::collection::vec(
        (
            (-30i32..30, -30i32..30, -5i32..5),
            (0.1f32..0.9, 0.1f32..0.9, 0.1f32..0.9),
        ),
        n,
    )
    .prop_map(|v| {
        v.into_iter()
            .map(|((x, y, z), (u, w, t))| ([x, y, z], [x as f32 + u, y as f32 + w, z as f32 + t]))
            .collect()
    })
}

fn level(points: &[Point], n_ref: usize) -> Level<'_> {
    Level { points, n_ref }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(96))]

    #[test]
    fn grid_equals_brute_force_grouping(cloud in arb_cloud(1..=400, 12.0), v in 0.05f32..3.0) {
        let mut keys = vec![0u64; cloud.len()];
        let vox = voxelize(&cloud, v, &mut keys).unwrap();
        let mut out = vec![[0.0f32; 3]; vox.len()];
        prop_assert_eq!(vox.write_centroids(&mut out), vox.len());
        let want = ref_grid(&cloud, v);
        let bits = |p: &[Point]| p.iter().map(|x| x.map(f32::to_bits)).collect::<Vec<_>>();
        prop_assert_eq!(bits(&out), bits(&want));
    }

    #[test]
    fn grid_membership_follows_the_lattice(cells in arb_jittered(1..=300)) {
        // Voxel 1 on integer cells: the origin is the floor of the minimum, so every point's
        // voxel is its lattice cell and the voxel count is the number of distinct cells.
        let pts: Vec<Point> = cells.iter().map(|c| c.1).collect();
        let mut distinct: Vec<[i32; 3]> = cells.iter().map(|c| [c.0[2], c.0[1], c.0[0]]).collect();
        distinct.sort_unstable();
        distinct.dedup();
        let mut keys = vec![0u64; pts.len()];
        let vox = voxelize(&pts, 1.0, &mut keys).unwrap();
        prop_assert_eq!(vox.len(), distinct.len());
        let mut out = vec![[0.0f32; 3]; vox.len()];
        vox.write_centroids(&mut out);
        // Output order is (iz, iy, ix): each centroid lies in its cell.
        for (p, c) in out.iter().zip(&distinct) {
            prop_assert_eq!([p[2].floor() as i32, p[1].floor() as i32, p[0].floor() as i32], *c);
        }
    }

    #[test]
    fn radius_tables_equal_brute_force(
        q_ref in arb_cloud(1..=150, 6.0),
        q_src in arb_cloud(0..=150, 6.0),
        s_ref in arb_cloud(1..=150, 6.0),
        s_src in arb_cloud(0..=150, 6.0),
        r in 0.1f32..4.0,
        limit in 1usize..40,
    ) {
        let q = [q_ref.as_slice(), q_src.as_slice()].concat();
        let s = [s_ref.as_slice(), s_src.as_slice()].concat();
        let got = table_of(level(&q, q_ref.len()), level(&s, s_ref.len()), r, limit);
        let want = ref_table(&q, q_ref.len(), &s, s_ref.len(), r, limit);
        prop_assert_eq!(got.1, want.1, "width");
        prop_assert_eq!(got.2, want.2, "pad");
        prop_assert!(got.1 <= limit);
        prop_assert_eq!(&got.0, &want.0);
        // Padding only at the end of a row; real entries index the row's own cloud.
        if got.1 > 0 {
            for (i, row) in got.0.chunks(got.1).enumerate() {
                let real = row.iter().take_while(|&&j| j != got.2).count();
                prop_assert!(row[real..].iter().all(|&j| j == got.2));
                for &j in &row[..real] {
                    prop_assert_eq!(i < q_ref.len(), (j as usize) < s_ref.len());
                }
            }
        }
    }

    #[test]
    fn build_equals_the_reference_cascade(
        r in arb_cloud(60..=300, 10.0),
        s in arb_cloud(60..=300, 10.0),
        limits in (1u16..30, 1u16..30, 1u16..30, 1u16..30),
        caps in (0u32..200, 0u32..100),
    ) {
        let config = small_config(8, [limits.0, limits.1, limits.2, limits.3]);
        let n = r.len().max(s.len()) as u32;
        // Level caps sometimes below the true counts: the build must fail with LevelPoints.
        let mut cap = Capacity::for_points(n);
        if (50..75).contains(&caps.1) {
            cap = cap.with_level(1, n.saturating_sub(caps.0 / 2).max(1));
        }
        if caps.1 >= 75 {
            cap = cap.with_level(2, (caps.0 / 2).clamp(1, n));
        }
        let levels = ref_levels(&config, &r, &s);
        let got = run_build(&config, &cap, &r, &s);
        match expected_error(&config, &cap, &levels) {
            Some(e) => prop_assert_eq!(got.err(), Some(e)),
            None => {
                let got = got.unwrap();
                let l = config.num_stages();
                prop_assert_eq!(got.levels.len(), l);
                for (lv, (mine, want)) in got.levels.iter().zip(&levels).enumerate() {
                    let bits = |p: &[Point]| p.iter().map(|x| x.map(f32::to_bits)).collect::<Vec<_>>();
                    prop_assert_eq!(bits(&mine.0), bits(&want.0), "level {}", lv);
                    prop_assert_eq!(mine.1, want.1);
                }
                let lvl = |i: usize| (&levels[i].0, levels[i].1);
                for lv in 0..l {
                    let (p, k) = lvl(lv);
                    let want = ref_table(p, k, p, k, config.radius(lv), config.neighbor_limit(lv));
                    prop_assert_eq!(&got.neighbors[lv], &want, "neighbors[{}]", lv);
                    if lv + 1 < l {
                        let (pq, kq) = lvl(lv + 1);
                        let want = ref_table(pq, kq, p, k, config.radius(lv), config.neighbor_limit(lv));
                        prop_assert_eq!(&got.subsampling[lv], &want, "subsampling[{}]", lv);
                    }
                    if lv >= 1 && lv + 1 < l {
                        let (ps, ks) = lvl(lv + 1);
                        let want = ref_table(p, k, ps, ks, config.radius(lv + 1), config.neighbor_limit(lv + 1));
                        prop_assert_eq!(&got.upsampling[lv], &want, "upsampling[{}]", lv);
                    }
                }
                prop_assert_eq!(got.upsampling[0].1, 0, "upsampling[0] is not built");
                prop_assert_eq!(got.upsampling.len(), l - 1);
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Bad inputs

fn box_cloud(nx: usize, ny: usize, nz: usize, step: f32) -> Vec<Point> {
    let mut v = Vec::new();
    for z in 0..nz {
        for y in 0..ny {
            for x in 0..nx {
                v.push([
                    (x as f32 + 0.5) * step,
                    (y as f32 + 0.5) * step,
                    (z as f32 + 0.5) * step,
                ]);
            }
        }
    }
    v
}

#[test]
fn bad_inputs_give_typed_errors() {
    let config = speal_core::Preset::GeoTransformer3DMatchSmall.config();
    let good = box_cloud(12, 12, 4, 0.05);
    let cap = Capacity::for_points(1000);
    assert!(run_build(&config, &cap, &good, &good).is_ok());

    assert_eq!(
        run_build(&config, &cap, &[], &good).err(),
        Some(Error::EmptyCloud {
            cloud: CloudId::Ref
        })
    );
    assert_eq!(
        run_build(&config, &cap, &good, &[[1.0, 2.0, 3.0]]).err(),
        Some(Error::TooFewPoints {
            cloud: CloudId::Src,
            what: Shortage::FinePoints,
            needed: 64,
            found: 1
        })
    );
    // All points identical: one voxel at level 1.
    let same = vec![[0.3f32, -0.2, 1.0]; 200];
    assert_eq!(
        run_build(&config, &cap, &good, &same).err(),
        Some(Error::TooFewPoints {
            cloud: CloudId::Src,
            what: Shortage::FinePoints,
            needed: 64,
            found: 1
        })
    );
    let mut nan = good.clone();
    nan[17][2] = f32::NAN;
    assert_eq!(
        run_build(&config, &cap, &nan, &good).err(),
        Some(Error::NonFiniteCoordinate {
            cloud: CloudId::Ref,
            index: 17
        })
    );
    let small = Capacity::for_points(100);
    assert_eq!(
        run_build(&config, &small, &good, &good).err(),
        Some(Error::CapacityExceeded {
            what: Resource::InputPoints,
            needed: good.len() as u64,
            capacity: 100
        })
    );
    // 12·12·4 input points at 5 cm spacing: one per level-1 voxel (5 cm).
    let capped = Capacity::for_points(1000).with_level(1, 500);
    assert_eq!(
        run_build(&config, &capped, &good, &good).err(),
        Some(Error::CapacityExceeded {
            what: Resource::LevelPoints(1),
            needed: 576,
            capacity: 500
        })
    );
    let capped = Capacity::for_points(1000).with_level(2, 50);
    assert_eq!(
        run_build(&config, &capped, &good, &good).err(),
        Some(Error::CapacityExceeded {
            what: Resource::LevelPoints(2),
            needed: 72,
            capacity: 50
        })
    );
    // 4·8·4 = 128 fine points in a 0.2 × 0.4 × 0.2 m box: only 2 superpoints of 0.2 m.
    let thin = box_cloud(4, 8, 4, 0.05);
    assert_eq!(
        run_build(&config, &cap, &good, &thin).err(),
        Some(Error::TooFewPoints {
            cloud: CloudId::Src,
            what: Shortage::Superpoints,
            needed: 4,
            found: 2
        })
    );
    // A skeleton model needs N_s superpoints.
    let mut speal = speal_core::Preset::SpealKittiSmall.config();
    speal.matching.num_points_in_patch = 8;
    let lidar = box_cloud(20, 20, 2, 0.6);
    let err = run_build(&speal, &Capacity::for_points(2000), &lidar, &lidar).err();
    assert!(
        matches!(
            err,
            Some(Error::TooFewPoints {
                what: Shortage::Superpoints,
                needed: 16,
                ..
            })
        ),
        "{err:?}"
    );
    // An arena shorter than the plan.
    let end = pyramid::build::bytes(&config, &cap);
    let (mut buf, off) = aligned(end);
    let mut carver = Carver::new(&mut buf[off..off + end - 64]).unwrap();
    assert!(matches!(
        pyramid::build(&config, &cap, &mut carver, &good, &good).err(),
        Some(Error::CapacityExceeded {
            what: Resource::Bytes,
            ..
        })
    ));
}

#[test]
fn minus_one_indices_are_voxels_of_their_own() {
    // facts §1.5: mn_z = 0.65 at v = 0.05 puts the origin above the minimum (index −1). Here
    // x and y indices of −1 occur together with the voxels the C++ key would alias them with.
    let v = 0.05f32;
    let inv = (1.0f64 / v as f64) as f32;
    let mn = 0.65f32;
    assert!((mn * inv).floor() * v > mn);
    let pts = [
        [mn, mn, mn],
        [mn + 0.51, mn + 0.01, mn + 0.01],
        [mn + 0.01, mn + 0.51, mn + 0.51],
        [mn + 0.26, mn + 0.26, mn + 0.26],
    ];
    let mut keys = [0u64; 4];
    let vox = voxelize(&pts, v, &mut keys).unwrap();
    assert_eq!(vox.len(), 4);
    assert_eq!(vox.frame().index(&pts[0]), [-1.0, -1.0, -1.0]);
    assert_eq!(ref_grid(&pts, v).len(), 4);
}
