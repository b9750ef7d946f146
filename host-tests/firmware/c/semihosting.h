/* Semihosting output and exit of the C firmware (startup.c). */
#ifndef SPEAL_FIRMWARE_SEMIHOSTING_H
#define SPEAL_FIRMWARE_SEMIHOSTING_H
#include <stdint.h>

/* Writes a NUL-terminated string to the host's console. */
void sh_write(const char *s);
/* Ends the emulation: exit status 0 when `ok`, 1 otherwise. */
void sh_exit(int ok) __attribute__((noreturn));
/* SysTick wraps since start (the counter is 24 bits). */
extern volatile uint32_t systick_wraps;

#endif
