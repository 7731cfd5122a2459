/* LM3S6965 (QEMU lm3s6965evb): 256 KiB flash at 0, 64 KiB SRAM at 0x20000000. */
MEMORY
{
    FLASH (rx) : ORIGIN = 0x00000000, LENGTH = 256K
    SRAM (rwx) : ORIGIN = 0x20000000, LENGTH = 64K
}

STACK_SIZE = 2048; /* painted at reset; the measured high-water mark is what the budget states */
/* .noinit: neither loaded nor zeroed, so a word there outlives a RESET (SYSRESETREQ): the stack's
 * high-water mark of the boots before it (startup.c) */

SECTIONS
{
    .text : {
        KEEP(*(.vectors))
        *(.text*)
        *(.rodata*)
        . = ALIGN(4);
    } > FLASH
    __data_load = LOADADDR(.data);
    .data : {
        __data_start = .;
        *(.data*)
        . = ALIGN(4);
        __data_end = .;
    } > SRAM AT > FLASH
    .bss (NOLOAD) : {
        __bss_start = .;
        *(.bss*)
        *(COMMON)
        . = ALIGN(4);
        __bss_end = .;
    } > SRAM
    .noinit (NOLOAD) : {
        . = ALIGN(4);
        *(.noinit*)
        . = ALIGN(4);
    } > SRAM
    .stack (NOLOAD) : {
        . = ALIGN(8);
        __stack_bottom = .;
        . = . + STACK_SIZE;
        __stack_top = .;
    } > SRAM
    /* QEMU has no flash controller: the calibration flash is modelled in RAM the image does not own
     * (not in .data/.bss, not zeroed at reset, so it survives a RESET). A real part uses its flash. */
    .flash_model 0x2000E000 (NOLOAD) : {
        *(.flash_model)
    } > SRAM
    /DISCARD/ : { *(.ARM.exidx*) *(.ARM.attributes) *(.comment) }
}
