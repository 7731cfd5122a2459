/* The two-slot calibration storage (PROTOCOL.md 5): pure logic over an NVM image. */
#ifndef KMZ_STORAGE_H
#define KMZ_STORAGE_H

#include <stdint.h>

#define KMZ_SLOT_SIZE 1024u
#define KMZ_SLOT_HEADER_SIZE 16u
#define KMZ_RECORD_CAPACITY (KMZ_SLOT_SIZE - KMZ_SLOT_HEADER_SIZE)
#define KMZ_STORAGE_SIZE (2u * KMZ_SLOT_SIZE)

typedef struct {
    int valid;
    uint8_t slot;
    uint32_t generation;
    uint16_t format, length, record_crc;
} kmz_slot_info;

/* The header of a slot, checked: magic, header CRC, length, and the record's CRC. */
kmz_slot_info kmz_storage_parse(const uint8_t *image, uint8_t slot);
/* The valid slot with the higher generation (valid = 0 when none). */
kmz_slot_info kmz_storage_active(const uint8_t *image);
/* The 16 header bytes for a record. */
void kmz_storage_header(uint32_t generation, uint16_t format, uint16_t length, uint16_t record_crc,
                        uint8_t out[KMZ_SLOT_HEADER_SIZE]);

#endif
