//! The core pyramid against the official GeoTransformer collate (golden `inputs.npz`).
//!
//! * Isolated levels: grid subsampling of the golden level s − 1 gives the golden level s as a
//!   set, bit for bit (same summation order: input order within a voxel), apart from voxels the
//!   C++ u64 key aliases (counted and explained, facts §1.5 step 4).
//! * Isolated tables: radius tables on the golden points give the golden neighbour sets row by
//!   row, with the same sequence of distances; rows that differ only by exact ties at the
//!   truncation boundary are counted and checked to be such ties.
//! * Full build from the raw input: levels equal the golden levels as sets (level 0 and 1 bit
//!   for bit, coarser levels within 1e-6 relative: their sums run in another point order), and
//!   the tables equal the golden tables after mapping points by coordinates, apart from rows
//!   whose differing entries are ties or sit within float rounding of a boundary.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use speal_core::ModelConfig;
use speal_core::input::Point;
use speal_core::pyramid::grid::{VoxelFrame, voxelize};
use speal_core::pyramid::radius::{RadiusScratch, radius_table};
use speal_core::pyramid::{self, Indices, Level, PyramidView, Table};
use speal_core::workspace::{Capacity, Carver};
use speal_host_tests::golden::{Golden, GoldenPyramid};
use speal_host_tests::golden_config;

const CASES: [&str; 2] = ["geotransformer_kitti_small", "geotransformer_3dmatch_small"];

fn d2(a: &Point, b: &Point) -> f32 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    dx * dx + dy * dy + dz * dz
}

fn bits(p: &Point) -> [u32; 3] {
    p.map(f32::to_bits)
}

/// An 8-byte aligned zeroed byte buffer of `n` bytes (kept alive by the returned vector).
fn aligned(n: usize) -> (Vec<u8>, usize) {
    let buf = vec![0u8; n + 8];
    let off = buf.as_ptr().align_offset(8);
    (buf, off)
}

fn split<'a>(lv: &Level<'a>) -> [&'a [Point]; 2] {
    let (a, b) = lv.points.split_at(lv.n_ref);
    [a, b]
}

/// The C++ extension's wrapping voxel key (facts §1.5 step 4), to explain aliased voxels.
fn cpp_key(frame: &VoxelFrame, mx: &Point, p: &Point) -> u64 {
    let v = frame.voxel;
    let nx = ((mx[0] - frame.origin[0]) / v).floor() as u64 + 1;
    let ny = ((mx[1] - frame.origin[1]) / v).floor() as u64 + 1;
    let i = frame.index(p).map(|x| x as i64 as u64);
    i[0].wrapping_add(nx.wrapping_mul(i[1]))
        .wrapping_add(nx.wrapping_mul(ny).wrapping_mul(i[2]))
}

/// Sum in input order times f32(1/count), as the C++ code averages a voxel.
fn centroid(points: &[Point]) -> Point {
    let mut s = [0.0f32; 3];
    for p in points {
        for a in 0..3 {
            s[a] += p[a];
        }
    }
    let k = (1.0f64 / points.len() as f64) as f32;
    s.map(|x| x * k)
}

/// Subsamples `cloud` with the core and returns (core centroids, centroids the C++ key
/// grouping would give, number of aliased C++ voxels).
fn subsample_with_alias_model(cloud: &[Point], voxel: f32) -> (Vec<Point>, Vec<Point>, usize) {
    let mut keys = vec![0u64; cloud.len()];
    let v = voxelize(cloud, voxel, &mut keys).unwrap();
    let mut mine = vec![[0.0f32; 3]; v.len()];
    assert_eq!(v.write_centroids(&mut mine), v.len());
    let frame = v.frame();
    let mut mx = [f32::NEG_INFINITY; 3];
    for p in cloud {
        for a in 0..3 {
            mx[a] = mx[a].max(p[a]);
        }
    }
    let mut by_key: BTreeMap<u64, (Vec<Point>, BTreeSet<[i64; 3]>)> = BTreeMap::new();
    for p in cloud {
        let e = by_key.entry(cpp_key(&frame, &mx, p)).or_default();
        e.0.push(*p);
        e.1.insert(frame.index(p).map(|x| x as i64));
    }
    let aliased = by_key.values().filter(|(_, t)| t.len() > 1).count();
    let cpp = by_key.values().map(|(pts, _)| centroid(pts)).collect();
    (mine, cpp, aliased)
}

fn sorted_bits(points: &[Point]) -> Vec<[u32; 3]> {
    let mut v: Vec<_> = points.iter().map(bits).collect();
    v.sort_unstable();
    v
}

#[test]
fn isolated_levels_are_bit_exact() {
    for case in CASES {
        let config = golden_config(case);
        let g = GoldenPyramid::load(&Golden::case(case).npz("inputs"), config.num_stages());
        let view = g.view();
        let mut total_aliased = 0;
        for s in 1..config.num_stages() {
            let prev = split(&view.levels[s - 1]);
            let want = split(&view.levels[s]);
            for c in 0..2 {
                let (mine, cpp, aliased) =
                    subsample_with_alias_model(prev[c], config.voxel_size(s));
                total_aliased += aliased;
                // The C++ grouping model reproduces the golden level exactly...
                assert_eq!(
                    sorted_bits(&cpp),
                    sorted_bits(want[c]),
                    "{case} level {s} cloud {c}"
                );
                // ...and the core differs from it only by the aliased voxels.
                if aliased == 0 {
                    assert_eq!(sorted_bits(&mine), sorted_bits(want[c]), "{case} level {s}");
                } else {
                    assert!(
                        mine.len() > cpp.len(),
                        "{case} level {s}: aliasing splits voxels"
                    );
                }
                println!(
                    "{case} level {s} cloud {c}: {} points, bit-exact as a set, {aliased} aliased C++ voxels",
                    mine.len()
                );
            }
        }
        println!("{case}: {total_aliased} aliased C++ voxels over all levels");
    }
}

/// Result of comparing one table.
#[derive(Debug, Default)]
struct TableDiff {
    rows: usize,
    /// Rows whose sets differ only by exact d² ties at the truncation boundary.
    boundary_ties: usize,
    /// Rows whose differing entries sit within float rounding of the radius or the boundary.
    near_boundary: usize,
}

fn golden_table(t: &(Vec<u32>, usize, u32)) -> Table<'_> {
    Table {
        indices: Indices::U32(&t.0),
        width: t.1,
        pad: t.2,
    }
}

fn row_set(row: &[u32], pad: u32) -> BTreeSet<u32> {
    row.iter().copied().filter(|&i| i != pad).collect()
}

/// Compares tables built on the golden points themselves (same indices): same width and pad,
/// same d² sequence per row, same sets up to exact ties at the truncation boundary.
fn compare_exact(
    name: &str,
    mine: &Table,
    want: &Table,
    queries: &[Point],
    supports: &[Point],
) -> TableDiff {
    assert_eq!(mine.width, want.width, "{name}: width");
    assert_eq!(mine.pad, want.pad, "{name}: pad");
    assert_eq!(mine.rows(), want.rows(), "{name}: rows");
    let mut diff = TableDiff {
        rows: want.rows(),
        ..TableDiff::default()
    };
    for (i, q) in queries.iter().enumerate().take(want.rows()) {
        let (a, b): (Vec<u32>, Vec<u32>) =
            (mine.row(i).iter().collect(), want.row(i).iter().collect());
        let (a, b) = (&a[..], &b[..]);
        let dist = |row: &[u32]| -> Vec<u32> {
            row.iter()
                .filter(|&&j| j != want.pad)
                .map(|&j| d2(q, &supports[j as usize]).to_bits())
                .collect()
        };
        assert_eq!(dist(a), dist(b), "{name} row {i}: distance sequence");
        let (sa, sb) = (row_set(a, mine.pad), row_set(b, want.pad));
        if sa == sb {
            continue;
        }
        // Only a tie straddling the truncation boundary can change the set.
        assert_eq!(
            sa.len(),
            mine.width,
            "{name} row {i}: differing row not full"
        );
        let boundary = d2(q, &supports[*a.last().unwrap() as usize]);
        for &j in sa.symmetric_difference(&sb) {
            assert_eq!(
                d2(q, &supports[j as usize]),
                boundary,
                "{name} row {i}: entry {j} differs but is not a boundary tie"
            );
        }
        diff.boundary_ties += 1;
    }
    diff
}

fn scratch_for(n: usize, limit: usize) -> (Vec<u64>, Vec<Point>, Vec<u64>, Vec<u64>) {
    (
        vec![0; n],
        vec![[0.0; 3]; n],
        vec![0; n],
        vec![0; 2 * limit],
    )
}

fn table_on<'o>(q: Level, s: Level, r: f32, limit: usize, out: &'o mut Vec<u32>) -> Table<'o> {
    let n = q.n_ref.max(q.n_src()).max(s.n_ref).max(s.n_src());
    let (mut a, mut b, mut c, mut d) = scratch_for(n, limit);
    let mut scratch = RadiusScratch {
        supports: &mut a,
        points: &mut b,
        queries: &mut c,
        candidates: &mut d,
    };
    *out = vec![0; q.points.len() * limit];
    radius_table(q, s, r, limit, out, &mut scratch).unwrap()
}

/// One table to rebuild: kind, queries, supports, radius, limit, golden table.
type Job<'a> = (
    &'static str,
    Level<'a>,
    Level<'a>,
    f32,
    usize,
    &'a (Vec<u32>, usize, u32),
);

#[test]
fn isolated_tables_match_up_to_boundary_ties() {
    for case in CASES {
        let config = golden_config(case);
        let l = config.num_stages();
        let g = GoldenPyramid::load(&Golden::case(case).npz("inputs"), l);
        let view = g.view();
        let lv = |s: usize| view.levels[s];
        let mut out = Vec::new();
        let mut total = 0;
        for s in 0..l {
            let kinds: Vec<Job> = {
                let mut k = vec![(
                    "neighbors",
                    lv(s),
                    lv(s),
                    config.radius(s),
                    config.neighbor_limit(s),
                    &g.neighbors[s],
                )];
                if s + 1 < l {
                    k.push((
                        "subsampling",
                        lv(s + 1),
                        lv(s),
                        config.radius(s),
                        config.neighbor_limit(s),
                        &g.subsampling[s],
                    ));
                    k.push((
                        "upsampling",
                        lv(s),
                        lv(s + 1),
                        config.radius(s + 1),
                        config.neighbor_limit(s + 1),
                        &g.upsampling[s],
                    ));
                }
                k
            };
            for (kind, q, sup, r, limit, want) in kinds {
                let name = format!("{case} {kind}[{s}]");
                let mine = table_on(q, sup, r, limit, &mut out);
                let d = compare_exact(&name, &mine, &golden_table(want), q.points, sup.points);
                println!(
                    "{name}: {} rows x {}, {} boundary-tie rows",
                    d.rows, mine.width, d.boundary_ties
                );
                assert!(d.boundary_ties * 100 <= d.rows, "{name}: too many tie rows");
                total += d.boundary_ties;
            }
        }
        println!("{case}: {total} boundary-tie rows over all tables");
    }
}

/// Index of every point of `mine` in `want` (per cloud, blocks kept), matching bit-exactly
/// where possible, else the nearest point within `rel` relative tolerance per coordinate.
fn match_points(name: &str, mine: &Level, want: &Level, rel: f32) -> (Vec<usize>, f32) {
    assert_eq!(mine.n_ref, want.n_ref, "{name}: n_ref");
    assert_eq!(mine.points.len(), want.points.len(), "{name}: length");
    let mut exact: HashMap<[u32; 3], usize> = HashMap::new();
    for (j, p) in want.points.iter().enumerate() {
        exact.insert(bits(p), j);
    }
    let mut map = vec![usize::MAX; mine.points.len()];
    let mut worst = 0.0f32;
    let mut used = vec![false; want.points.len()];
    for (i, p) in mine.points.iter().enumerate() {
        let src = i >= mine.n_ref;
        let j = match exact.get(&bits(p)) {
            Some(&j) if (j >= want.n_ref) == src => j,
            _ => {
                let range = if src {
                    want.n_ref..want.points.len()
                } else {
                    0..want.n_ref
                };
                let err = |q: &Point| {
                    (0..3)
                        .map(|a| (p[a] - q[a]).abs() / p[a].abs().max(1.0))
                        .fold(0.0f32, f32::max)
                };
                let j = range
                    .min_by(|&a, &b| err(&want.points[a]).total_cmp(&err(&want.points[b])))
                    .unwrap();
                let e = err(&want.points[j]);
                assert!(
                    e <= rel,
                    "{name}: point {i} {p:?} has no golden match ({e})"
                );
                worst = worst.max(e);
                j
            }
        };
        assert!(!used[j], "{name}: golden point {j} matched twice");
        used[j] = true;
        map[i] = j;
    }
    (map, worst)
}

/// Compares a table of the full build with the golden one through the point maps. Rows whose
/// sets differ must differ only in entries that are exact ties at the boundary or lie within
/// float rounding (relative 1e-5) of the boundary distance or of r².
#[allow(clippy::too_many_arguments)]
fn compare_mapped(
    name: &str,
    mine: &Table,
    want: &Table,
    q_map: &[usize],
    s_map: &[usize],
    golden_q: &[Point],
    golden_s: &[Point],
    r: f32,
) -> TableDiff {
    assert_eq!(mine.pad, want.pad, "{name}: pad");
    assert_eq!(mine.rows(), want.rows(), "{name}: rows");
    let mut diff = TableDiff {
        rows: want.rows(),
        ..TableDiff::default()
    };
    let r2 = r * r;
    let near = |x: f32, y: f32| (x - y).abs() <= 1e-5 * y.abs().max(f32::MIN_POSITIVE);
    for (i, &gi) in q_map.iter().enumerate().take(mine.rows()) {
        let sa: BTreeSet<u32> = mine
            .row(i)
            .iter()
            .filter(|&j| j != mine.pad)
            .map(|j| s_map[j as usize] as u32)
            .collect();
        let sb = row_set(&want.row(gi).iter().collect::<Vec<_>>(), want.pad);
        if sa == sb {
            continue;
        }
        let q = &golden_q[gi];
        let dist = |j: u32| d2(q, &golden_s[j as usize]);
        let boundary = sb.iter().map(|&j| dist(j)).fold(0.0f32, f32::max);
        let mut tie = true;
        for &j in sa.symmetric_difference(&sb) {
            let d = dist(j);
            tie &= d == boundary;
            assert!(
                d == boundary || near(d, boundary) || near(d, r2),
                "{name} row {i}: entry {j} (d² {d}, boundary {boundary}, r² {r2}) differs"
            );
        }
        if tie {
            diff.boundary_ties += 1;
        } else {
            diff.near_boundary += 1;
        }
    }
    diff
}

fn build_case(
    config: &ModelConfig,
    cap: &Capacity,
    r: &[Point],
    s: &[Point],
    arena: &mut [u8],
) -> usize {
    let mut carver = Carver::new(arena).unwrap();
    let view = pyramid::build(config, cap, &mut carver, r, s).unwrap();
    assert_eq!(view.levels.len(), config.num_stages());
    carver.offset()
}

#[test]
fn full_build_matches_the_golden_pyramid() {
    for case in CASES {
        let config = golden_config(case);
        let l = config.num_stages();
        let inputs = Golden::case(case).npz("inputs");
        let g = GoldenPyramid::load(&inputs, l);
        let gv = g.view();
        let raw = |name: &str| speal_host_tests::golden::points(inputs.get(name).f32());
        let (ref_raw, src_raw) = (raw("ref_points_raw"), raw("src_points_raw"));
        let cap = Capacity::for_points(ref_raw.len().max(src_raw.len()) as u32);
        let end = pyramid::build::bytes(&config, &cap);
        let (mut buf, off) = aligned(end);
        let arena = &mut buf[off..off + end];
        // The pyramid takes exactly its planned regions.
        assert_eq!(build_case(&config, &cap, &ref_raw, &src_raw, arena), end);

        let mut carver = Carver::new(arena).unwrap();
        let view: PyramidView =
            pyramid::build(&config, &cap, &mut carver, &ref_raw, &src_raw).unwrap();
        let mut maps = Vec::new();
        for s in 0..l {
            let (map, worst) = match_points(
                &format!("{case} level {s}"),
                &view.levels[s],
                &gv.levels[s],
                1e-6,
            );
            if s <= 1 {
                assert_eq!(worst, 0.0, "{case} level {s} must be bit-exact");
            }
            println!(
                "{case} level {s}: {} + {} points, worst relative coordinate difference {worst:e}",
                view.levels[s].n_ref,
                view.levels[s].n_src()
            );
            maps.push(map);
        }
        let check =
            |kind: &str, s: usize, mine: &Table, want: &Table, q: usize, sup: usize, r: f32| {
                let name = format!("{case} {kind}[{s}]");
                assert_eq!(mine.width, want.width, "{name}: width");
                let d = compare_mapped(
                    &name,
                    mine,
                    want,
                    &maps[q],
                    &maps[sup],
                    gv.levels[q].points,
                    gv.levels[sup].points,
                    r,
                );
                println!(
                    "{name}: {} rows x {}, {} boundary-tie rows, {} near-boundary rows",
                    d.rows, mine.width, d.boundary_ties, d.near_boundary
                );
                assert!(
                    (d.boundary_ties + d.near_boundary) * 100 <= d.rows,
                    "{name}"
                );
            };
        for s in 0..l {
            check(
                "neighbors",
                s,
                &view.neighbors[s],
                &gv.neighbors[s],
                s,
                s,
                config.radius(s),
            );
            if s + 1 < l {
                check(
                    "subsampling",
                    s,
                    &view.subsampling[s],
                    &gv.subsampling[s],
                    s + 1,
                    s,
                    config.radius(s),
                );
            }
            if s >= 1 && s + 1 < l {
                check(
                    "upsampling",
                    s,
                    &view.upsampling[s],
                    &gv.upsampling[s],
                    s,
                    s + 1,
                    config.radius(s + 1),
                );
            }
        }
        assert_eq!(view.upsampling[0].width, 0, "upsampling[0] is not built");
    }
}
