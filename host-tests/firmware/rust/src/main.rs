//! Bare-metal firmware: registers the 3DMatch redkitchen pair (voxelised at 8 cm, in flash)
//! with `speal-micro` (blob in flash) in a `static` arena sized by `workspace_bytes` at compile
//! time, prints the transform, the inlier count, the SysTick cycles and guest instructions of
//! every stage and the stack used, and exits through semihosting with 0 only when the
//! transform and the inlier count equal the host's golden (`../data/expected.bin`) bit for bit.
//!
//! Built and run by `host-tests/firmware/run-qemu.sh` (one board feature: `an386`, `an500`).
#![no_std]
#![no_main]

mod board;

use core::mem::MaybeUninit;

use cortex_m_rt::entry;
use cortex_m_semihosting::hprintln;
use speal_core::input::Point;
use speal_core::workspace::{Arena, MICRO_CAPACITY, STACK_BUDGET};
use speal_core::{Model, Options, Preset, Stage, register_staged, workspace_bytes};

use board::{Stack, now};

/// The arena the whole registration runs in, sized at compile time.
const ARENA_BYTES: usize = workspace_bytes(&Preset::SpealMicro.config(), &MICRO_CAPACITY);

#[unsafe(link_section = ".arena")]
static mut ARENA: MaybeUninit<Arena<ARENA_BYTES>> = MaybeUninit::uninit();

static BLOB: &[u8] = speal_core::include_blob!("../../data/micro.speal");
static REF: &[u8] = speal_core::include_blob!("../../data/ref.f32");
static SRC: &[u8] = speal_core::include_blob!("../../data/src.f32");
static EXPECTED: &[u8] = speal_core::include_blob!("../../data/expected.bin");

#[entry]
fn main() -> ! {
    board::exit(run())
}

fn run() -> bool {
    let mut p = match cortex_m::Peripherals::take() {
        Some(p) => p,
        None => return false,
    };
    let per_tick = board::start_clock(&mut p.SYST);

    let model = match Model::open(BLOB) {
        Ok(m) => m,
        Err(e) => {
            hprintln!("model: {}", e);
            return false;
        }
    };
    if *model.config() != Preset::SpealMicro.config() {
        hprintln!("model: not the speal-micro configuration the arena is sized for");
        return false;
    }
    let (ref_points, src): (&[Point], &[Point]) =
        (bytemuck::cast_slice(REF), bytemuck::cast_slice(SRC));
    hprintln!(
        "blob {} bytes, arena {} bytes, ref {} points, src {} points",
        BLOB.len(),
        ARENA_BYTES,
        ref_points.len(),
        src.len()
    );

    // SAFETY: the only reference to ARENA, taken once; zeroed before it is read as bytes.
    let arena: &'static mut Arena<ARENA_BYTES> = unsafe {
        let ptr = &raw mut ARENA;
        let a = &mut *ptr;
        a.as_mut_ptr().write_bytes(0, 1);
        a.assume_init_mut()
    };
    let painted = Stack::paint(256);

    let mut marks = [0u64; Stage::ALL.len() + 1];
    let mut done = 0;
    marks[0] = now();
    let result = register_staged(
        &model,
        &MICRO_CAPACITY,
        arena.as_mut_slice(),
        src,
        ref_points,
        Options::default(),
        |stage| {
            done = stage as usize + 1;
            marks[done] = now();
        },
    );
    let stack = painted.used();
    let out = match result {
        Ok(out) => out,
        Err(e) => {
            hprintln!("register: {}", e);
            return false;
        }
    };
    let mut total = 0u64;
    for (i, stage) in Stage::ALL.iter().enumerate() {
        let cycles = marks[i + 1] - marks[i];
        total += cycles;
        hprintln!(
            "stage {:<12} cycles {:>12} instructions {:>13}",
            stage.name(),
            cycles,
            (cycles as f64 * per_tick) as u64
        );
    }
    hprintln!(
        "total              cycles {:>12} instructions {:>13}",
        total,
        (total as f64 * per_tick) as u64
    );
    hprintln!("stack {} bytes (budget {})", stack, STACK_BUDGET);
    let mut bits = [0u32; 17];
    for (i, row) in out.transform.iter().enumerate() {
        hprintln!(
            "transform [{:>13.9} {:>13.9} {:>13.9} {:>13.9}]",
            row[0],
            row[1],
            row[2],
            row[3]
        );
        for (j, v) in row.iter().enumerate() {
            bits[4 * i + j] = v.to_bits();
        }
    }
    bits[16] = out.inliers;
    hprintln!("inliers {}", out.inliers);
    let expected: &[u32] = bytemuck::cast_slice(EXPECTED);
    let same = expected == bits.as_slice();
    if same {
        hprintln!("bit-identical to the host golden: yes");
    } else {
        hprintln!("bit-identical to the host golden: NO");
        for (i, (g, w)) in bits.iter().zip(expected).enumerate() {
            if g != w {
                hprintln!("  word {}: got {:#010x} expected {:#010x}", i, g, w);
            }
        }
    }
    same && done == Stage::ALL.len() && stack <= STACK_BUDGET
}
