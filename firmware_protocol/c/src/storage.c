/* Two slots, a generation counter and CRCs: a power cut at any byte leaves the old or the new record. */
#include "kmz_protocol.h"
#include "kmz_storage.h"

static uint16_t u16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }
static uint32_t u32(const uint8_t *p) { return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24); }

kmz_slot_info kmz_storage_parse(const uint8_t *image, uint8_t slot)
{
    kmz_slot_info info = {0, 0, 0, 0, 0, 0};
    const uint8_t *h = image + (uint32_t)slot * KMZ_SLOT_SIZE;
    info.slot = slot;
    if (h[0] != 'K' || h[1] != 'M' || h[2] != 'Z' || h[3] != 'C') {
        return info;
    }
    if (kmz_crc16(h, KMZ_SLOT_HEADER_SIZE - 2u, KMZ_CRC16_INIT) != u16(h + 14)) {
        return info;
    }
    info.generation = u32(h + 4);
    info.format = u16(h + 8);
    info.length = u16(h + 10);
    info.record_crc = u16(h + 12);
    if (info.generation == 0xFFFFFFFFu || info.length > KMZ_RECORD_CAPACITY) {
        return info;
    }
    if (kmz_crc16(h + KMZ_SLOT_HEADER_SIZE, info.length, KMZ_CRC16_INIT) != info.record_crc) {
        return info;
    }
    info.valid = 1;
    return info;
}

kmz_slot_info kmz_storage_active(const uint8_t *image)
{
    kmz_slot_info a = kmz_storage_parse(image, 0), b = kmz_storage_parse(image, 1);
    if (a.valid && b.valid) {
        return a.generation >= b.generation ? a : b;
    }
    return a.valid ? a : b;
}

void kmz_storage_header(uint32_t generation, uint16_t format, uint16_t length, uint16_t record_crc,
                        uint8_t out[KMZ_SLOT_HEADER_SIZE])
{
    uint16_t crc;
    out[0] = 'K'; out[1] = 'M'; out[2] = 'Z'; out[3] = 'C';
    out[4] = (uint8_t)generation; out[5] = (uint8_t)(generation >> 8);
    out[6] = (uint8_t)(generation >> 16); out[7] = (uint8_t)(generation >> 24);
    out[8] = (uint8_t)format; out[9] = (uint8_t)(format >> 8);
    out[10] = (uint8_t)length; out[11] = (uint8_t)(length >> 8);
    out[12] = (uint8_t)record_crc; out[13] = (uint8_t)(record_crc >> 8);
    crc = kmz_crc16(out, 14, KMZ_CRC16_INIT);
    out[14] = (uint8_t)crc; out[15] = (uint8_t)(crc >> 8);
}
