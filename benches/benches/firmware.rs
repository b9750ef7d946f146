//! `speal-micro` on emulated Cortex-M boards: runs `host-tests/firmware/run-qemu.sh` (the
//! Rust and the C firmware on MPS2 AN386, Cortex-M4F, and AN500, Cortex-M7) and prints the
//! guest instruction counts of one registration (2 × ~1 900 points) with the latency they
//! suggest at a stated clock.
//!
//! Budget (issue: embedded): ≤ 1.68 · 10⁹ guest instructions per registration, i.e. 10 s at
//! 168 MHz (an STM32F4-class Cortex-M4F) if every instruction took one cycle; QEMU counts
//! instructions, not cycles, so this is an estimate (flash wait states and multi-cycle FPU
//! operations make real cycles higher, the M7's dual issue lower). Issue: performance: at least
//! 2× fewer guest instructions than with the portable GEMM kernel that the packed one replaced
//! (1.534 · 10⁹ for the Rust firmware, 1.541 · 10⁹ for the C one, same boards and preset), i.e.
//! a budget of half those. Skipped, with a message, where qemu-system-arm or arm-none-eabi-gcc
//! is not installed.

use std::process::Command;

const BUDGET_INSTRUCTIONS: f64 = 1.68e9;
/// Guest instructions per registration with the portable GEMM kernel, per firmware language.
const PORTABLE_KERNEL: [(&str, f64); 2] = [("rust", 1.534e9), ("c", 1.541e9)];
const CLOCKS_MHZ: [(&str, f64); 2] = [("Cortex-M4F", 168.0), ("Cortex-M7", 216.0)];

fn main() {
    // `cargo bench` passes its own flags (e.g. `--bench`); this harness takes none.
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    for tool in ["qemu-system-arm", "arm-none-eabi-gcc"] {
        let found = Command::new("sh")
            .args(["-c", &format!("command -v {tool}")])
            .output()
            .is_ok_and(|o| o.status.success());
        if !found {
            println!(
                "firmware: skipped, {tool} is not installed (see host-tests/firmware/run-qemu.sh)"
            );
            return;
        }
    }
    let summary = std::env::temp_dir().join(format!("speal-firmware-{}.txt", std::process::id()));
    let status = Command::new("bash")
        .arg(root.join("host-tests/firmware/run-qemu.sh"))
        .arg("--summary")
        .arg(&summary)
        .status()
        .expect("running run-qemu.sh");
    let text = std::fs::read_to_string(&summary).unwrap_or_default();
    let _ = std::fs::remove_file(&summary);
    for line in text.lines() {
        let words: Vec<&str> = line.split_whitespace().collect();
        let total = words
            .iter()
            .position(|w| *w == "total")
            .and_then(|i| words.get(i + 1))
            .and_then(|w| w.parse::<f64>().ok());
        let (Some(total), [lang, board, ..]) = (total, words.as_slice()) else {
            continue;
        };
        let at: Vec<String> = CLOCKS_MHZ
            .iter()
            .map(|(core, mhz)| format!("{:.1} s at {mhz} MHz ({core})", total / (mhz * 1e6)))
            .collect();
        let fewer = PORTABLE_KERNEL
            .iter()
            .find(|(l, _)| lang.eq_ignore_ascii_case(l))
            .map(|(_, before)| {
                format!(
                    "; {:.2}× fewer than the portable kernel's {:.3}e9 (budget ≥ 2×: {})",
                    before / total,
                    before / 1e9,
                    if before / total >= 2.0 {
                        "within"
                    } else {
                        "UNDER"
                    }
                )
            })
            .unwrap_or_default();
        println!(
            "firmware {lang} {board}: {:.3}e9 guest instructions per registration (budget {:.2}e9: {}){fewer}; {}",
            total / 1e9,
            BUDGET_INSTRUCTIONS / 1e9,
            if total <= BUDGET_INSTRUCTIONS {
                "within"
            } else {
                "OVER"
            },
            at.join(", ")
        );
    }
    assert!(status.success(), "run-qemu.sh failed");
}
