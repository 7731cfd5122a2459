/* Cortex-M3 start-up for the LM3S6965: vector table, .data copy, .bss clear, stack painting. */
#include <stdint.h>

#include "port.h"

extern uint32_t __data_load[], __data_start[], __data_end[], __bss_start[], __bss_end[];
extern uint32_t __stack_bottom[], __stack_top[];
extern int main(void);

void reset_handler(void);
void systick_handler(void);
void uart0_handler(void);

static void default_handler(void)
{
    for (;;) {
    }
}

__attribute__((section(".vectors"), used)) static void (*const vectors[16 + 8])(void) = {
    (void (*)(void))(uintptr_t)__stack_top, /* initial SP */
    reset_handler,
    default_handler, /* NMI */
    default_handler, /* HardFault */
    default_handler, default_handler, default_handler, 0, 0, 0, 0,
    default_handler, /* SVCall */
    default_handler, 0,
    default_handler, /* PendSV */
    systick_handler,
    default_handler, default_handler, default_handler, default_handler, default_handler, /* IRQ 0..4: GPIO */
    uart0_handler,                                                                     /* IRQ 5: UART0 */
    default_handler, default_handler,
};

/* The worst mark of the boots before a RESET: RESET repaints the stack, and must not hide a peak.
 * Valid while its check word matches (a power-up leaves both random: a false match overstates). */
#define KEPT_CHECK(mark) ((mark) ^ 0x6B6D7A31u)
__attribute__((section(".noinit"))) static uint32_t kept_mark, kept_check;

void reset_handler(void)
{
    uint32_t *p, *sp;
    if (kept_check != KEPT_CHECK(kept_mark) || kept_mark > (uint32_t)((uintptr_t)__stack_top - (uintptr_t)__stack_bottom))
        kept_mark = 0; /* a power-up */
    kept_check = KEPT_CHECK(kept_mark);
    for (p = __data_start; p < __data_end; p++) *p = __data_load[p - __data_start];
    for (p = __bss_start; p < __bss_end; p++) *p = 0;
    /* paint the stack below the present frame: the high-water mark is the first word not painted */
    __asm__ volatile("mov %0, sp" : "=r"(sp));
    for (p = __stack_bottom; p < sp - 16; p++) *p = STACK_PAINT;
    main();
    for (;;) {
    }
}

uint32_t port_stack_high_water(void)
{
    uint32_t *p = __stack_bottom, painted;
    while (p < __stack_top && *p == STACK_PAINT) p++;
    painted = (uint32_t)((uintptr_t)__stack_top - (uintptr_t)p);
    return painted > kept_mark ? painted : kept_mark;
}

void port_keep_stack_mark(void)
{
    kept_mark = port_stack_high_water();
    kept_check = KEPT_CHECK(kept_mark);
}
