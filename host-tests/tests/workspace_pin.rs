//! Pins the exact workspace bytes of every preset, so any growth shows up as a diff here.

use speal_core::error::{Error, Resource};
use speal_core::workspace::{self, Capacity, Workspace, workspace_bytes};
use speal_core::{ModelConfig, Preset};

const CAP: Capacity = Capacity::geometric(20_000, 2);
// The size query is a `const fn`: firmware can size a static arena at compile time.
const KITTI_BYTES: usize = workspace_bytes(&ModelConfig::geotransformer_kitti(), &CAP);

#[test]
fn preset_workspace_bytes_are_pinned() {
    let pinned: &[(Preset, usize)] = &[
        // Pyramid 32 081 024 + backbone 211 051 008 (checked by hand for this entry)
        // + transformer 14 363 904 + matching 1 745 408 + registration 2 723 328.
        (Preset::GeoTransformerKitti, 261_964_672),
        (Preset::GeoTransformer3DMatch, 258_044_288),
        // + SEM 4 139 968; transformer 20 425 280 with 64 skeleton tokens.
        (Preset::SpealKitti, 272_168_000),
        (Preset::GeoTransformerKittiSmall, 94_206_016),
        (Preset::GeoTransformer3DMatchSmall, 81_625_152),
        (Preset::SpealKittiSmall, 97_487_488),
    ];
    for &(p, bytes) in pinned {
        assert_eq!(workspace_bytes(&p.config(), &CAP), bytes, "{}", p.name());
    }
    assert_eq!(KITTI_BYTES, 261_964_672);
    // A LiDAR-style capacity with per-level caps.
    let lidar = Capacity::for_points(20_000)
        .with_level(1, 8_000)
        .with_level(2, 3_000)
        .with_level(3, 1_200)
        .with_level(4, 500);
    assert_eq!(
        workspace_bytes(&ModelConfig::geotransformer_kitti(), &lidar),
        199_330_880
    );
}

/// Streaming attention (spec §3.6): the transformer's workspace is affine in the token count
/// (no L² term), checked as equal second differences over superpoint capacities.
#[test]
fn transformer_workspace_is_linear_in_tokens() {
    use speal_core::transformer::plan;
    for p in Preset::ALL {
        let c = p.config();
        // Multiples of 16 superpoints keep every region a multiple of the 64-byte alignment.
        let at = |n: u32| plan::bytes(&c, &Capacity::for_points(n)) as i64;
        let (a, b, d) = (at(512), at(1024), at(1536));
        assert_eq!(
            b - a,
            d - b,
            "{}: transformer bytes grow linearly",
            p.name()
        );
        let skel = speal_core::skeleton::plan::bytes;
        let (a, b, d) = (
            skel(&c, &Capacity::for_points(512)) as i64,
            skel(&c, &Capacity::for_points(1024)) as i64,
            skel(&c, &Capacity::for_points(1536)) as i64,
        );
        assert_eq!(b - a, d - b, "{}: SEM bytes grow linearly", p.name());
    }
}

/// The pyramid's regions by hand, KITTI at 20 000 points per cloud (40 000 stacked rows),
/// limits [55, 52, 47, 43, 52]; every size is already a multiple of 64 except the last.
#[test]
fn pyramid_regions_are_pinned() {
    const CAP: Capacity = Capacity::for_points(20_000);
    let c = ModelConfig::geotransformer_kitti();
    let rows = 40_000;
    let mut want = vec![("input.points", rows * 12)];
    want.extend([1, 2, 3, 4].map(|_| ("pyramid.points", rows * 12)));
    want.extend([55, 52, 47, 43, 52].map(|l| ("pyramid.neighbors", rows * l * 4)));
    want.extend([55, 52, 47, 43].map(|l| ("pyramid.subsampling", rows * l * 4)));
    want.extend([47, 43, 52].map(|l| ("pyramid.upsampling", rows * l * 4)));
    want.extend([
        ("pyramid.scratch.keys", 20_000 * 8),
        ("pyramid.scratch.queries", 20_000 * 8),
        ("pyramid.scratch.points", 20_000 * 12),
        // 2 × the largest limit (55) u64 candidates: 880 bytes, padded to 896.
        ("pyramid.scratch.candidates", 2 * 55 * 8),
    ]);
    let got: Vec<_> = workspace::regions(&c, &CAP)
        .take(speal_core::pyramid::build::region_count(&c))
        .map(|r| (r.name, r.bytes))
        .collect();
    assert_eq!(got, want);
    let end = workspace::region_offset(&c, &CAP, want.len());
    let sum: usize = want.iter().map(|w| w.1.next_multiple_of(64)).sum();
    assert_eq!(end, sum);
    // Scratch: 160 000 + 160 000 + 240 000 + 896 = 560 896 bytes; 97 040 896 in all.
    assert_eq!(sum, 97_040_896);
}

#[test]
fn regions_tile_the_workspace_exactly() {
    for p in Preset::ALL {
        let c = p.config();
        let mut end = 0;
        for (i, r) in workspace::regions(&c, &CAP).enumerate() {
            let off = workspace::region_offset(&c, &CAP, i);
            assert_eq!(off % workspace::REGION_ALIGN, 0);
            assert!(off >= end);
            end = off + r.bytes;
        }
        assert_eq!(
            end.next_multiple_of(workspace::REGION_ALIGN),
            workspace_bytes(&c, &CAP)
        );
    }
}

#[test]
fn arena_checks_size_and_alignment() {
    let c = Preset::GeoTransformer3DMatchSmall.config();
    let cap = Capacity::for_points(300);
    let need = workspace_bytes(&c, &cap);
    let mut words = vec![0u64; need / 8 + 8];
    let arena = Bytes(bytemuck::cast_slice_mut(&mut words));
    let mut arena = arena;
    let mut ws = Workspace::new(&mut arena.as_mut_slice()[..need], &c, &cap).unwrap();
    assert!(ws.region_mut(0).is_some());
    let small = &mut arena.as_mut_slice()[..need - 1];
    assert_eq!(
        Workspace::new(small, &c, &cap).err(),
        Some(Error::CapacityExceeded {
            what: Resource::Bytes,
            needed: need as u64,
            capacity: need as u64 - 1
        })
    );
    let odd = &mut arena.as_mut_slice()[1..need + 1];
    assert_eq!(
        Workspace::new(odd, &c, &cap).err(),
        Some(Error::MemoryMisaligned { required: 8 })
    );
    let bad = Capacity::for_points(300).with_level(2, 400);
    assert_eq!(
        Workspace::new(arena.as_mut_slice(), &c, &bad).err(),
        Some(Error::InvalidCapacity {
            field: "level_points"
        })
    );
    let mut skel = Capacity::for_points(300);
    skel.skeleton = 8;
    let speal = Preset::SpealKittiSmall.config();
    assert_eq!(
        skel.validate(&speal),
        Err(Error::CapacityExceeded {
            what: Resource::SkeletonPoints,
            needed: 16,
            capacity: 8
        })
    );
}

/// A byte arena borrowed from aligned words.
struct Bytes<'a>(&'a mut [u8]);

impl Bytes<'_> {
    fn as_mut_slice(&mut self) -> &mut [u8] {
        self.0
    }
}
