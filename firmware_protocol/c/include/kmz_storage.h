/*
 * Non-volatile memory as real parts have it, and the two-slot calibration storage over it (PROTOCOL.md 5).
 *
 * The HAL erases whole pages (erased bytes read 0xFF) and programs whole words, each word once between
 * erases (ECC flash forbids a second programming; an EEPROM with an atomic erase-and-write says so
 * with `rewritable`). Layout, from address 0: slot 0, slot 1 (slot_size bytes each, whole pages), the
 * boot counter log (log_size bytes, whole pages), then one page of board settings (the I2C address).
 * Every call returns 0, or -1 when the memory failed (the board answers STORAGE_ERROR).
 */
#ifndef KMZ_STORAGE_H
#define KMZ_STORAGE_H

#include <stdint.h>

#define KMZ_SLOT_HEADER_SIZE 16u
#define KMZ_MAX_WORD 8u

typedef struct {
    int (*read)(void *ctx, uint32_t address, uint8_t *data, uint16_t length);
    int (*erase_page)(void *ctx, uint32_t address);                             /* address: a page start */
    int (*program)(void *ctx, uint32_t address, const uint8_t *data, uint16_t length); /* whole, erased words */
    /* Slow memory (an EEPROM at 3.4 ms a byte): erase_page and program may queue the work and return;
     * busy says it is not done yet, and read waits for it. NULL: every call has finished when it returns. */
    int (*busy)(void *ctx);
    void *ctx;
    uint16_t page_size;  /* erase unit, bytes */
    uint8_t word_size;   /* program unit, bytes: 1, 2, 4 or 8; the slot header needs 16 bytes aligned */
    uint8_t rewritable;  /* 1: a word may be programmed again without an erase (EEPROM) */
    uint16_t slot_size;  /* bytes of one calibration slot, header included: whole pages */
    uint16_t log_size;   /* bytes of the boot counter log: whole pages, two at least unless rewritable */
} kmz_nvm;

typedef struct {
    int valid;
    uint8_t slot;
    uint32_t generation;
    uint16_t format, length, record_crc;
} kmz_slot_info;

#define KMZ_STORAGE_CAPACITY(nvm) ((uint16_t)((nvm)->slot_size - KMZ_SLOT_HEADER_SIZE))
#define KMZ_STORAGE_SLOT(nvm, slot) ((uint32_t)(slot) * (uint32_t)(nvm)->slot_size)
#define KMZ_STORAGE_LOG(nvm) (2u * (uint32_t)(nvm)->slot_size)
#define KMZ_STORAGE_SETTINGS(nvm) (KMZ_STORAGE_LOG(nvm) + (uint32_t)(nvm)->log_size)
#define KMZ_STORAGE_SIZE(nvm) (KMZ_STORAGE_SETTINGS(nvm) + (uint32_t)(nvm)->page_size)

/* A slot's header checked (magic, header CRC, length) and its record's CRC, read in small chunks. */
int kmz_storage_parse(const kmz_nvm *nvm, uint8_t slot, kmz_slot_info *info);
/* The valid slot with the higher generation (info->valid = 0 when none). */
int kmz_storage_active(const kmz_nvm *nvm, kmz_slot_info *info);
/* CRC-16/CCITT-FALSE of length bytes at address, read in small chunks. */
int kmz_storage_crc(const kmz_nvm *nvm, uint32_t address, uint16_t length, uint16_t *crc);
/* Erase the pages that cover [address, address + length) and are not blank already (slow rewritable
 * memory, busy and rewritable set: every page, unread; its port leaves a byte that already reads 0xFF). */
int kmz_storage_erase(const kmz_nvm *nvm, uint32_t address, uint32_t length);
/* Make a slot invalid: erase the page its header is in (no word is ever programmed twice). */
int kmz_storage_retire(const kmz_nvm *nvm, uint8_t slot);
/* The 16 header bytes for a record. */
void kmz_storage_header(uint32_t generation, uint16_t format, uint16_t length, uint16_t record_crc,
                        uint8_t out[KMZ_SLOT_HEADER_SIZE]);
/* At boot: the new boot counter, appended to the log (one entry a boot; a page erased only when the log
 * wraps into it, and the other page still holds the newest entry). */
int kmz_storage_boot(const kmz_nvm *nvm, uint32_t *boot_counter);

#endif
