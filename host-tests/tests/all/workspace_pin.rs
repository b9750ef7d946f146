//! Pins the exact workspace bytes of every preset, so any growth shows up as a diff here.

use speal_core::error::{Error, Resource};
use speal_core::workspace::{self, Capacity, Phase, Workspace, workspace_bytes};
use speal_core::{ModelConfig, Preset};

const CAP: Capacity = Capacity::geometric(20_000, 2);
/// The planning rule of the 64 MiB budget: levels shrink by 5/2 (the subsampling measured on
/// the KITTI benchmark pair is 2.27–2.64× per level).
const LIDAR: Capacity = Capacity::geometric_ratio(20_000, 5, 2);
// The size query is a `const fn`: firmware can size a static arena at compile time.
const KITTI_BYTES: usize = workspace_bytes(&ModelConfig::geotransformer_kitti(), &LIDAR);

#[test]
fn preset_workspace_bytes_are_pinned() {
    // (preset, levels halving, levels shrinking by 5/2)
    // KITTI at 5/2: pyramid points 791 808 + the plan 60 153 856, which peaks at level 4's
    // second block (the skip features of levels 1–3, level 4's output and unary2 product).
    let pinned: &[(Preset, usize, usize)] = &[
        (Preset::GeoTransformerKitti, 109_906_112, 60_945_664),
        (Preset::GeoTransformer3DMatch, 90_955_456, 55_874_816),
        // The SEM and 64 skeleton tokens: the head fits beside the kept features: no byte
        // above the KITTI plan.
        (Preset::SpealKitti, 109_906_112, 60_945_664),
        (Preset::GeoTransformerKittiSmall, 29_044_928, 16_699_648),
        (Preset::GeoTransformer3DMatchSmall, 23_977_792, 15_503_808),
        (Preset::SpealKittiSmall, 29_044_928, 16_699_648),
    ];
    for &(p, halving, lidar) in pinned {
        let got = (
            workspace_bytes(&p.config(), &CAP),
            workspace_bytes(&p.config(), &LIDAR),
        );
        assert_eq!(got, (halving, lidar), "{}", p.name());
    }
    assert_eq!(
        (1..5).map(|s| LIDAR.level(s)).collect::<Vec<_>>(),
        [8_000, 3_200, 1_280, 512]
    );
    assert_eq!(KITTI_BYTES, 60_945_664);
    for p in [Preset::GeoTransformerKitti, Preset::SpealKitti] {
        assert!(
            workspace_bytes(&p.config(), &LIDAR) <= 64 << 20,
            "{}",
            p.name()
        );
    }
}

/// `speal-micro` on a microcontroller: its f16 blob fits 1 MiB of flash, its arena at
/// [`workspace::MICRO_CAPACITY`] (2 × 2 048 points, levels halving) fits 12 MiB, and the
/// stack budget the firmwares check is 128 KiB (they measure 96 488 bytes in Rust, 50 652 in
/// C). With every level at 2 048 points (no subsampling assumed) the arena would be 14.1 MB.
#[test]
fn micro_preset_fits_a_microcontroller() {
    use speal_core::tensor::DType;
    let c = Preset::SpealMicro.config();
    let blob = speal_exporter::blob::random_blob(&c, DType::F16, 1).unwrap();
    let arena = workspace_bytes(&c, &workspace::MICRO_CAPACITY);
    let flat = Capacity {
        skeleton: 16,
        ..Capacity::for_points(2048)
    };
    assert_eq!(
        (blob.len(), arena, workspace_bytes(&c, &flat)),
        (317_698, 3_812_160, 14_051_136)
    );
    assert!(blob.len() <= 1 << 20 && arena <= 12 << 20);
    assert_eq!(workspace::STACK_BUDGET, 128 << 10);
    let levels: Vec<u32> = (0..4).map(|s| workspace::MICRO_CAPACITY.level(s)).collect();
    assert_eq!(levels, [2048, 1024, 512, 256]);
}

/// The greedy plan is never below the bytes live at its busiest step (a bound no plan
/// beats), and for the KITTI layout it reaches it.
#[test]
fn plan_reaches_the_live_bound() {
    use speal_core::backbone::layout::head_step;
    for p in Preset::ALL {
        let c = p.config();
        for cap in [CAP, LIDAR] {
            let plan = workspace::plan(&c, &cap);
            let steps = head_step(&c) as usize + 1;
            let mut live = vec![0usize; steps];
            for i in 0..plan.len() {
                let b = plan.get(i).unwrap();
                for l in &mut live[b.first as usize..=b.last as usize] {
                    *l += b.padded();
                }
            }
            let bound = *live.iter().max().unwrap();
            assert!(plan.bytes >= bound, "{}", p.name());
            println!("{}: plan {} bound {bound}", p.name(), plan.bytes);
            if p == Preset::GeoTransformerKitti {
                assert_eq!(plan.bytes, bound);
            }
        }
    }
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

/// The pyramid's regions by hand, KITTI at 20 000 points per cloud (40 000 stacked rows, so
/// u16 indices), limits [55, 52, 47, 43, 52]; every size is already a multiple of 64 except
/// the last.
#[test]
fn pyramid_regions_are_pinned() {
    const CAP: Capacity = Capacity::for_points(20_000);
    let c = ModelConfig::geotransformer_kitti();
    let rows = 40_000;
    let mut want = vec![("input.points", rows * 12)];
    want.extend([1, 2, 3, 4].map(|_| ("pyramid.points", rows * 12)));
    want.extend([55, 52, 47, 43, 52].map(|l| ("pyramid.neighbors", rows * l * 2)));
    want.extend([55, 52, 47, 43].map(|l| ("pyramid.subsampling", rows * l * 2)));
    want.extend([47, 43, 52].map(|l| ("pyramid.upsampling", rows * l * 2)));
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
    // In the register workspace the points are kept for the whole call; the tables are built
    // per level in the static plan (the upsampling tables hold their nearest column only).
    let listed: Vec<_> = workspace::regions(&c, &CAP)
        .filter(|r| r.name.starts_with("input.") || r.name.starts_with("pyramid."))
        .map(|r| (r.name, r.bytes, r.phase))
        .collect();
    for (got, want) in listed.iter().zip(&want).take(5) {
        assert_eq!((got.0, got.1, got.2), (want.0, want.1, Phase::Kept));
    }
    let up: Vec<_> = listed
        .iter()
        .filter(|r| r.0 == "pyramid.upsampling")
        .map(|r| (r.1, r.2))
        .collect();
    assert_eq!(up, [(rows * 2, Phase::Backbone); 3]);
    // Scratch: 160 000 + 160 000 + 240 000 + 896 = 560 896 bytes; 50 000 896 in all.
    assert_eq!(sum, 50_000_896);
}

/// Regions live at the same step never share a byte; every region is aligned and inside the
/// arena, and the arena ends with the highest region; the head's regions tile its buffer.
#[test]
fn live_regions_never_overlap() {
    for p in Preset::ALL {
        let c = p.config();
        for cap in [CAP, LIDAR] {
            let total = workspace_bytes(&c, &cap);
            let regs: Vec<_> = workspace::regions(&c, &cap)
                .enumerate()
                .map(|(i, r)| (r, workspace::region_offset(&c, &cap, i)))
                .collect();
            let mut end = 0;
            for (r, off) in &regs {
                assert_eq!(off % workspace::REGION_ALIGN, 0, "{}", r.name);
                assert!(off + r.bytes <= total, "{}: {}", p.name(), r.name);
                end = end.max(off + r.padded());
            }
            assert_eq!(end, total, "{}", p.name());
            for (i, (a, oa)) in regs.iter().enumerate() {
                for (b, ob) in &regs[i + 1..] {
                    if a.bytes == 0 || b.bytes == 0 || !a.meets(b) {
                        continue;
                    }
                    let apart = oa + a.bytes <= *ob || ob + b.bytes <= *oa;
                    assert!(apart, "{}: {} and {} overlap", p.name(), a.name, b.name);
                }
            }
            let head: Vec<_> = regs
                .iter()
                .filter(|(r, _)| r.phase == Phase::Head)
                .collect();
            for w in head.windows(2) {
                assert_eq!(w[1].1, w[0].1 + w[0].0.padded(), "{}", w[1].0.name);
            }
        }
    }
}

/// A buffer is handed out only at the steps it is live, and buffers live together are
/// handed out disjoint.
#[test]
fn steps_hand_out_live_buffers_only() {
    use speal_core::backbone::layout::{Kind, Steps, block_step};
    let c = Preset::GeoTransformerKittiSmall.config();
    let cap = Capacity::for_points(300);
    let plan = workspace::plan(&c, &cap);
    let mut words = vec![0u64; plan.bytes / 8 + 1];
    let mut steps = Steps::new(bytemuck::cast_slice_mut(&mut words), plan).unwrap();
    steps.at(block_step(0, 0, 0)).unwrap();
    let [stem, f0] = steps.get([Kind::Stem, Kind::Features(0)]).unwrap();
    assert!(!stem.is_empty() && !f0.is_empty());
    assert_eq!(steps.get([Kind::Features(1)]).err(), Some(Error::Internal));
    assert_eq!(
        steps.get([Kind::Stem, Kind::Stem]).err(),
        Some(Error::Internal)
    );
    steps.at(block_step(1, 1, 0)).unwrap();
    assert_eq!(steps.get([Kind::Stem]).err(), Some(Error::Internal));
    assert_eq!(steps.at(block_step(0, 0, 0)), Err(Error::Internal));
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
