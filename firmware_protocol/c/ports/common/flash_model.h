/*
 * A RAM-backed model of NOR flash with ECC, for targets whose emulator has no flash controller
 * (QEMU's lm3s6965evb) and for the host build: erase by whole pages (to 0xFF), program by whole,
 * aligned words, each word once between erases. Anything else fails (-1) and leaves memory unchanged,
 * as a real flash controller refuses it; the board must answer STORAGE_ERROR.
 */
#ifndef KMZ_FLASH_MODEL_H
#define KMZ_FLASH_MODEL_H

#include <stdint.h>

#include "kmz_storage.h"

typedef struct {
    uint8_t *memory;
    uint32_t size;
    uint32_t refused;    /* operations a real controller refuses (the board's fault): a test reads it */
    uint32_t fail_after; /* inject a failing memory: every operation after this many fails (0: never) */
    uint32_t operations;
} kmz_flash_model;

/* memory: size bytes; erased if it does not hold a formatted image yet (cold start). */
void kmz_flash_model_init(kmz_flash_model *flash, uint8_t *memory, uint32_t size);
/* The HAL functions over it, the geometry filled in. */
void kmz_flash_model_nvm(kmz_flash_model *flash, kmz_nvm *nvm, uint16_t page_size, uint8_t word_size,
                         uint16_t slot_size, uint16_t log_size);

#endif
