/* Minimal Cortex-M start-up and semihosting for the C firmware: the vector table, a reset
 * handler that copies .data, zeroes .bss, enables the FPU and calls main, a SysTick handler
 * counting wraps, and a HardFault handler that exits through semihosting. */
#include <stdint.h>

#include "semihosting.h"

extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss, _stack_top;
int main(void);

volatile uint32_t systick_wraps;

static uint32_t semihost(uint32_t op, uint32_t arg) {
    register uint32_t r0 __asm__("r0") = op;
    register uint32_t r1 __asm__("r1") = arg;
    __asm__ volatile("bkpt 0xAB" : "+r"(r0) : "r"(r1) : "memory");
    return r0;
}

void sh_write(const char *s) { semihost(0x04 /* SYS_WRITE0 */, (uint32_t)s); }

void sh_exit(int ok) {
    /* SYS_EXIT with ADP_Stopped_ApplicationExit (status 0) or ADP_Stopped_RunTimeError. */
    semihost(0x18, ok ? 0x20026u : 0x20023u);
    for (;;) {
    }
}

void reset_handler(void) {
    uint32_t *src = &_sidata;
    for (uint32_t *dst = &_sdata; dst < &_edata;) *dst++ = *src++;
    for (uint32_t *dst = &_sbss; dst < &_ebss;) *dst++ = 0;
    /* CPACR: full access to CP10 and CP11 (the FPU). */
    *(volatile uint32_t *)0xE000ED88u |= 0xFu << 20;
    __asm__ volatile("dsb\n\tisb" ::: "memory");
    sh_exit(main() == 0);
}

static void hard_fault_handler(void) {
    sh_write("hard fault\n");
    sh_exit(0);
}

static void default_handler(void) {
    sh_write("unexpected exception\n");
    sh_exit(0);
}

static void systick_handler(void) { systick_wraps++; }

__attribute__((section(".vectors"), used)) static void (*const vectors[16])(void) = {
    (void (*)(void))(&_stack_top),
    reset_handler,
    default_handler,    /* NMI */
    hard_fault_handler, /* HardFault */
    hard_fault_handler, /* MemManage */
    hard_fault_handler, /* BusFault */
    hard_fault_handler, /* UsageFault */
    0, 0, 0, 0,
    default_handler, /* SVCall */
    default_handler, /* DebugMonitor */
    0,
    default_handler, /* PendSV */
    systick_handler,
};
