//! Pins the exact workspace bytes of every preset, so any growth shows up as a diff here.

use speal_core::error::{Error, Resource};
use speal_core::workspace::{self, Capacity, Phase, Workspace, workspace_bytes};
use speal_core::{ModelConfig, Preset};

const CAP: Capacity = Capacity::geometric(20_000, 2);
// The size query is a `const fn`: firmware can size a static arena at compile time.
const KITTI_BYTES: usize = workspace_bytes(&ModelConfig::geotransformer_kitti(), &CAP);

#[test]
fn preset_workspace_bytes_are_pinned() {
    let pinned: &[(Preset, usize)] = &[
        // Kept 41 890 048 (points 930 000 + fine 20 480 000 + coarse 20 480 000, padded)
        // + max(backbone phase 129 561 984, head phase 18 832 640): the pyramid's tables and
        // the backbone's working buffers, and after them the transformer (14 363 904),
        // matching (1 745 408) and registration (2 723 328) in the same bytes.
        (Preset::GeoTransformerKitti, 171_452_032),
        (Preset::GeoTransformer3DMatch, 138_146_176),
        // The head phase grows to 29 035 968 (SEM and 64 skeleton tokens), still under the
        // backbone phase.
        (Preset::SpealKitti, 171_452_032),
        (Preset::GeoTransformerKittiSmall, 67_163_776),
        (Preset::GeoTransformer3DMatchSmall, 51_442_048),
        (Preset::SpealKittiSmall, 67_163_776),
    ];
    for &(p, bytes) in pinned {
        assert_eq!(workspace_bytes(&p.config(), &CAP), bytes, "{}", p.name());
    }
    assert_eq!(KITTI_BYTES, 171_452_032);
    assert_eq!(
        workspace::phase_bytes(&ModelConfig::geotransformer_kitti(), &CAP),
        [41_890_048, 129_561_984, 18_832_640]
    );
    // A LiDAR-style capacity with per-level caps.
    let lidar = Capacity::for_points(20_000)
        .with_level(1, 8_000)
        .with_level(2, 3_000)
        .with_level(3, 1_200)
        .with_level(4, 500);
    assert_eq!(
        workspace_bytes(&ModelConfig::geotransformer_kitti(), &lidar),
        137_490_368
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
    let got: Vec<_> = (0..)
        .map_while(|i| workspace::pyramid_region(&c, &CAP, i))
        .map(|r| (r.name, r.bytes))
        .collect();
    assert_eq!(got, want);
    assert_eq!(got.len(), speal_core::pyramid::build::region_count(&c));
    let end = speal_core::pyramid::build::bytes(&c, &CAP);
    let sum: usize = want.iter().map(|w| w.1.next_multiple_of(64)).sum();
    assert_eq!(end, sum);
    // In the register workspace the points are kept for the whole call and the tables and
    // scratch die with the backbone.
    let listed: Vec<_> = workspace::regions(&c, &CAP)
        .filter(|r| r.name.starts_with("input.") || r.name.starts_with("pyramid."))
        .map(|r| (r.name, r.bytes, r.phase))
        .collect();
    assert_eq!(listed.len(), want.len());
    for (i, (got, want)) in listed.iter().zip(&want).enumerate() {
        assert_eq!((got.0, got.1), *want);
        let phase = if i < 5 { Phase::Kept } else { Phase::Backbone };
        assert_eq!(got.2, phase, "{}", got.0);
    }
    // Scratch: 160 000 + 160 000 + 240 000 + 896 = 560 896 bytes; 97 040 896 in all.
    assert_eq!(sum, 97_040_896);
}

/// The kept regions tile the front of the arena; the backbone and head phases each tile the
/// rest from the same start (they are laid over each other); the larger one ends the arena.
#[test]
fn regions_tile_the_workspace_exactly() {
    for p in Preset::ALL {
        let c = p.config();
        let mut ends = [0usize; 3];
        let mut seen = [false; 3];
        let mut last_phase = Phase::Kept;
        for (i, r) in workspace::regions(&c, &CAP).enumerate() {
            let off = workspace::region_offset(&c, &CAP, i);
            assert_eq!(off % workspace::REGION_ALIGN, 0);
            let k = r.phase as usize;
            // Phases are listed in order, each once.
            assert!(r.phase as usize >= last_phase as usize, "{}", r.name);
            last_phase = r.phase;
            if !seen[k] && k > 0 {
                assert_eq!(
                    off,
                    ends[0].next_multiple_of(64),
                    "{}: {}",
                    p.name(),
                    r.name
                );
            } else if seen[k] {
                assert_eq!(
                    off,
                    ends[k].next_multiple_of(64),
                    "{}: {}",
                    p.name(),
                    r.name
                );
            } else {
                assert_eq!(off, 0);
            }
            seen[k] = true;
            ends[k] = off + r.bytes;
        }
        assert!(seen.iter().all(|&s| s), "{}", p.name());
        let [kept, backbone, head] = workspace::phase_bytes(&c, &CAP);
        assert_eq!(ends[0].next_multiple_of(64), kept);
        assert_eq!(ends[1].next_multiple_of(64), kept + backbone);
        assert_eq!(ends[2].next_multiple_of(64), kept + head);
        assert_eq!(kept + backbone.max(head), workspace_bytes(&c, &CAP));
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

/// A carver scope hands out bytes after its parent's regions; once it is dropped the same
/// bytes are handed out again (how the head reuses the backbone phase), and a scope is
/// bounded by the arena like its parent.
#[test]
fn carver_scopes_overlay() {
    use speal_core::workspace::Carver;
    let mut words = vec![0u64; 64];
    let bytes: &mut [u8] = bytemuck::cast_slice_mut(&mut words);
    let base = bytes.as_ptr() as usize;
    let mut carver = Carver::new(bytes).unwrap();
    let kept = carver.take::<f32>(16).unwrap();
    kept.fill(7.0);
    let first = {
        let mut scope = carver.scope();
        let a = scope.take::<f32>(32).unwrap();
        a.fill(1.0);
        assert_eq!(scope.offset(), 64 + 128);
        assert!(scope.take::<u8>(512 - 192 + 1).is_err());
        a.as_ptr() as usize
    };
    assert_eq!(carver.offset(), 64);
    let b = carver.take::<f32>(32).unwrap();
    assert_eq!(b.as_ptr() as usize, first);
    assert_eq!(first - base, 64);
    // Taken regions are zeroed; the kept region is untouched.
    assert!(b.iter().all(|&v| v == 0.0));
    assert!(kept.iter().all(|&v| v == 7.0));
}
