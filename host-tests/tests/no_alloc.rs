//! `speal_core::register` allocates nothing: a counting global allocator around the system one,
//! armed only for the call, sees zero allocations, reallocations and frees while the std build
//! (the GEMM's fast kernels, picked at run time) registers real pairs. Everything the inputs
//! need (blob, clouds, arena) is allocated before the counter is armed.
//!
//! Its own test binary (`harness = false`): the counter is process-wide, and the libtest
//! harness's threads would allocate beside the call.

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use speal_core::input::Point;
use speal_core::workspace::{Capacity, MICRO_CAPACITY, workspace_bytes};
use speal_core::{Model, ModelConfig, Options, register};
use speal_exporter::blob::AlignedBytes;
use speal_host_tests::golden::Golden;
use speal_host_tests::{golden_blob, golden_config, workspace_root};

/// The system allocator, counting the calls made while armed.
struct Counting;

static ARMED: AtomicBool = AtomicBool::new(false);
static CALLS: AtomicUsize = AtomicUsize::new(0);

fn note() {
    if ARMED.load(Ordering::SeqCst) {
        CALLS.fetch_add(1, Ordering::SeqCst);
    }
}

// SAFETY: every method forwards to `System` with the caller's arguments unchanged; the
// counter is an atomic increment and allocates nothing.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        // SAFETY: the caller's contract for `alloc` is `System::alloc`'s.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note();
        // SAFETY: as for `alloc`.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        // SAFETY: `ptr` and `layout` come from this allocator, that is from `System`.
        unsafe { System.realloc(ptr, layout, new_size) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        note();
        // SAFETY: `ptr` and `layout` come from this allocator, that is from `System`.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Runs `register` on a prepared pair with the counter armed; the heap calls it made.
fn allocations(model: &Model<'_>, cap: &Capacity, src: &[Point], reference: &[Point]) -> usize {
    let config: &ModelConfig = model.config();
    let mut arena = vec![0u64; workspace_bytes(config, cap).div_ceil(8)];
    let bytes: &mut [u8] = bytemuck::cast_slice_mut(&mut arena);
    CALLS.store(0, Ordering::SeqCst);
    ARMED.store(true, Ordering::SeqCst);
    let out = register(model, cap, bytes, src, reference, Options::default());
    ARMED.store(false, Ordering::SeqCst);
    let calls = CALLS.load(Ordering::SeqCst);
    let out = out.expect("register");
    assert!(out.transform.iter().flatten().all(|v| v.is_finite()));
    calls
}

fn read_points(path: &Path) -> Vec<Point> {
    let bytes = std::fs::read(path).unwrap();
    bytes
        .chunks_exact(12)
        .map(|c| {
            core::array::from_fn(|i| f32::from_le_bytes(c[4 * i..4 * i + 4].try_into().unwrap()))
        })
        .collect()
}

fn main() {
    // The counter sees what it should: one allocation and one free while armed.
    CALLS.store(0, Ordering::SeqCst);
    ARMED.store(true, Ordering::SeqCst);
    drop(std::hint::black_box(vec![1u8; 16]));
    ARMED.store(false, Ordering::SeqCst);
    assert_eq!(
        CALLS.load(Ordering::SeqCst),
        2,
        "the counting allocator missed calls"
    );

    let kernel = speal_core::linalg::kernels::Kernel::detect();
    println!(
        "no_alloc: GEMM kernel {kernel:?}, mode {:?}",
        speal_core::linalg::gemm::MODE
    );

    // `speal-micro` (f16 weights, skeleton branch on) on the firmware's 3DMatch pair.
    let data = workspace_root().join("host-tests/firmware/data");
    let blob = AlignedBytes::copy_from(&std::fs::read(data.join("micro.speal")).unwrap());
    let model = Model::open(blob.as_slice()).unwrap();
    let (r, s) = (
        read_points(&data.join("ref.f32")),
        read_points(&data.join("src.f32")),
    );
    let n = allocations(&model, &MICRO_CAPACITY, &s, &r);
    println!(
        "no_alloc: speal-micro, {} + {} points: {n} heap calls",
        s.len(),
        r.len()
    );
    assert_eq!(n, 0, "register allocated on the speal-micro pair");

    // The official 3DMatch golden case (f32 weights) on its raw pair.
    let case = "geotransformer_3dmatch_small";
    let config = golden_config(case);
    let blob = golden_blob(case);
    let model = Model::open(blob.as_slice()).unwrap();
    assert_eq!(*model.config(), config);
    let inputs = Golden::case(case).npz("inputs");
    let pts = |name: &str| speal_host_tests::golden::points(inputs.get(name).f32());
    let (r, s) = (pts("ref_points_raw"), pts("src_points_raw"));
    let cap = Capacity::for_points(r.len().max(s.len()) as u32);
    let n = allocations(&model, &cap, &s, &r);
    println!(
        "no_alloc: {case}, {} + {} points: {n} heap calls",
        s.len(),
        r.len()
    );
    assert_eq!(n, 0, "register allocated on the {case} pair");
    println!("no_alloc: ok");
}
