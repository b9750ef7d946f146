//! Replays the seed corpus (`seeds/<target>/`) and every regression input found by fuzzing
//! (`regressions/<target>/`) through the harnesses: the fast check CI runs on stable Rust.

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::Path;

/// No single allocation may exceed 256 MiB while replaying: a header that sizes a buffer
/// from a declared count (the LAS regression) then aborts the test instead of passing
/// slowly. The harnesses' own arenas stay under 64 MiB.
struct Capped;

const ALLOCATION_LIMIT: usize = 256 << 20;

// SAFETY: forwards to the system allocator; refusing a request (null) is allowed.
unsafe impl GlobalAlloc for Capped {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if layout.size() > ALLOCATION_LIMIT {
            return core::ptr::null_mut();
        }
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size > ALLOCATION_LIMIT {
            return core::ptr::null_mut();
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Capped = Capped;

type Harness = fn(&[u8]);

const TARGETS: [(&str, Harness); 6] = [
    ("model_open", speal_fuzz::model_open),
    ("model_mutate", speal_fuzz::model_mutate),
    ("cloud_read", speal_fuzz::cloud_read),
    ("checkpoint_import", speal_fuzz::checkpoint_import),
    ("register", speal_fuzz::register),
    ("c_abi", speal_fuzz::c_abi),
];

#[test]
fn seeds_and_regressions_pass_every_harness() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    for (name, harness) in TARGETS {
        let mut inputs = 0;
        for folder in ["seeds", "regressions"] {
            let Ok(dir) = std::fs::read_dir(root.join(folder).join(name)) else {
                continue;
            };
            let mut files: Vec<_> = dir.map(|e| e.unwrap().path()).collect();
            files.sort();
            for file in files {
                let start = std::time::Instant::now();
                harness(&std::fs::read(&file).unwrap());
                // A hang is a finding too (fuzz/run.sh stops at 20 s under ASan).
                let took = start.elapsed().as_secs_f64();
                assert!(took < 10.0, "{}: {took:.1} s", file.display());
                inputs += 1;
            }
        }
        assert!(
            inputs > 0,
            "{name}: no seed inputs (run `cargo run --bin make_seeds`)"
        );
        println!("{name}: {inputs} inputs");
    }
}
