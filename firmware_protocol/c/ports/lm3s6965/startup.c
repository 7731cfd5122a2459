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

void reset_handler(void)
{
    uint32_t *p, *sp;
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
    uint32_t *p = __stack_bottom;
    while (p < __stack_top && *p == STACK_PAINT) p++;
    return (uint32_t)((uintptr_t)__stack_top - (uintptr_t)p);
}
