//! What both firmware binaries share: the SysTick clock (wraps counted by the exception), the
//! instructions-per-cycle calibration, stack painting, and the exits through semihosting
//! (panic and HardFault exit with status 1).
// Each binary includes this file as a module and uses what it needs.
#![allow(dead_code)]

use core::sync::atomic::{AtomicU32, Ordering};

use cortex_m::peripheral::SYST;
use cortex_m::peripheral::syst::SystClkSource;
use cortex_m_rt::{ExceptionFrame, exception};
use cortex_m_semihosting::{debug, hprintln};

/// SysTick wraps (the counter is 24 bits).
static WRAPS: AtomicU32 = AtomicU32::new(0);
const RELOAD: u32 = 0x00FF_FFFF;
/// Stack painting pattern, for the high-water mark.
const PAINT: u32 = 0x5EA1_5EA1;

#[exception]
fn SysTick() {
    WRAPS.fetch_add(1, Ordering::Relaxed);
}

#[exception]
unsafe fn HardFault(frame: &ExceptionFrame) -> ! {
    hprintln!("hard fault at pc {:#010x}", frame.pc());
    debug::exit(debug::EXIT_FAILURE);
    park()
}

#[panic_handler]
fn panic(info: &core::panic::PanicInfo<'_>) -> ! {
    hprintln!("panic: {}", info);
    debug::exit(debug::EXIT_FAILURE);
    park()
}

/// Waits for interrupts forever (after a semihosting exit, which does not return under QEMU).
fn park() -> ! {
    loop {
        cortex_m::asm::wfi();
    }
}

/// Ends the emulation with status 0 when `ok`, 1 otherwise.
pub fn exit(ok: bool) -> ! {
    debug::exit(if ok {
        debug::EXIT_SUCCESS
    } else {
        debug::EXIT_FAILURE
    });
    park()
}

/// Starts SysTick on the processor clock, counting wraps; returns the guest instructions per
/// SysTick cycle, measured on a loop of 2²¹ instructions (`subs`, `bne`): under QEMU's
/// `-icount` every instruction takes the same virtual time.
pub fn start_clock(syst: &mut SYST) -> f64 {
    syst.set_clock_source(SystClkSource::Core);
    syst.set_reload(RELOAD);
    syst.clear_current();
    syst.enable_interrupt();
    syst.enable_counter();
    // The counter reads 0 until its first reload.
    while SYST::get_current() == 0 {}
    let n: u32 = 1 << 20;
    let t0 = now();
    // SAFETY: a register-only countdown loop.
    unsafe {
        core::arch::asm!("2:", "subs {0}, {0}, #1", "bne 2b", inout(reg) n => _, options(nomem, nostack));
    }
    let ticks = now() - t0;
    hprintln!(
        "calibration: {} instructions in {} SysTick cycles",
        2 * n,
        ticks
    );
    2.0 * n as f64 / ticks as f64
}

/// SysTick cycles since [`start_clock`].
pub fn now() -> u64 {
    loop {
        let w = WRAPS.load(Ordering::Relaxed);
        let current = SYST::get_current();
        if WRAPS.load(Ordering::Relaxed) == w {
            return w as u64 * (RELOAD as u64 + 1) + (RELOAD - current) as u64;
        }
    }
}

unsafe extern "C" {
    static __sheap: u32;
    static _stack_start: u32;
}

/// The free stack below the caller's frame, painted by [`Stack::paint`].
#[derive(Debug)]
pub struct Stack {
    low: usize,
    top: usize,
}

impl Stack {
    /// Paints the RAM between the statics and the current frame (leaving `margin` bytes).
    pub fn paint(margin: usize) -> Stack {
        let low = ((&raw const __sheap) as usize).next_multiple_of(4);
        let top = (&raw const _stack_start) as usize;
        let sp = cortex_m::register::msp::read() as usize;
        let mut p = low;
        while p + margin < sp {
            // SAFETY: [__sheap, sp − margin) is free RAM between the statics and the stack.
            unsafe { (p as *mut u32).write_volatile(PAINT) };
            p += 4;
        }
        Stack { low, top }
    }

    /// Bytes of stack used: from the top down to the lowest word no longer painted.
    pub fn used(&self) -> usize {
        let mut p = self.low;
        // SAFETY: reads of RAM painted by `paint` or used as stack since.
        while p < self.top && unsafe { (p as *const u32).read_volatile() } == PAINT {
            p += 4;
        }
        self.top - p
    }
}
