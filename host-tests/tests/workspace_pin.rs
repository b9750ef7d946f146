//! Pins the exact workspace bytes of every preset, so any growth shows up as a diff here.

use speal_core::error::{Error, Resource};
use speal_core::workspace::{self, Arena, Capacity, Workspace, workspace_bytes};
use speal_core::{ModelConfig, Preset};

const CAP: Capacity = Capacity::for_points(20_000);
// The size query is a `const fn`: firmware can size a static arena at compile time.
const KITTI_BYTES: usize = workspace_bytes(&ModelConfig::geotransformer_kitti(), &CAP);

#[test]
fn preset_workspace_bytes_are_pinned() {
    let pinned: &[(Preset, usize)] = &[
        (Preset::GeoTransformerKitti, 96_720_000),
        (Preset::GeoTransformer3DMatch, 55_280_000),
        (Preset::SpealKitti, 96_720_000),
        (Preset::GeoTransformerKittiSmall, 96_720_000),
        (Preset::GeoTransformer3DMatchSmall, 55_280_000),
        (Preset::SpealKittiSmall, 96_720_000),
    ];
    for &(p, bytes) in pinned {
        assert_eq!(workspace_bytes(&p.config(), &CAP), bytes, "{}", p.name());
    }
    assert_eq!(KITTI_BYTES, 96_720_000);
    // A LiDAR-style capacity with per-level caps.
    let lidar = Capacity::for_points(20_000)
        .with_level(1, 8_000)
        .with_level(2, 3_000)
        .with_level(3, 1_200)
        .with_level(4, 500);
    assert_eq!(
        workspace_bytes(&ModelConfig::geotransformer_kitti(), &lidar),
        24_832_064
    );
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
    let mut arena = Box::new(Arena::<1_000_000>::new());
    assert!(need < 1_000_000);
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
