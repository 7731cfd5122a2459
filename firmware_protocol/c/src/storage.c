/* Two slots, a generation counter and CRCs: a power cut at any byte leaves the old or the new record.
 * Only page erases and word programming; every HAL error is passed up. */
#include "kmz_protocol.h"
#include "kmz_storage.h"

#define CHUNK 16u /* bytes read at a time: no buffer the size of the memory */

static uint16_t u16(const uint8_t *p) { return (uint16_t)((unsigned)p[0] | ((unsigned)p[1] << 8)); }
static uint32_t u32(const uint8_t *p) { return (uint32_t)u16(p) | ((uint32_t)u16(p + 2) << 16); }

int kmz_storage_crc(const kmz_nvm *nvm, uint32_t address, uint16_t length, uint16_t *crc)
{
    uint8_t chunk[CHUNK];
    uint16_t done = 0, n;
    *crc = KMZ_CRC16_INIT;
    while (done < length) {
        n = (uint16_t)((uint16_t)(length - done) > CHUNK ? CHUNK : (uint16_t)(length - done));
        if (nvm->read(nvm->ctx, address + done, chunk, n)) return -1;
        *crc = kmz_crc16(chunk, n, *crc);
        done = (uint16_t)(done + n);
    }
    return 0;
}

int kmz_storage_parse(const kmz_nvm *nvm, uint8_t slot, kmz_slot_info *info)
{
    uint8_t h[KMZ_SLOT_HEADER_SIZE];
    uint16_t crc;
    uint32_t base = KMZ_STORAGE_SLOT(nvm, slot);
    info->valid = 0;
    info->slot = slot;
    info->generation = 0;
    info->format = info->length = info->record_crc = 0;
    if (nvm->read(nvm->ctx, base, h, KMZ_SLOT_HEADER_SIZE)) return -1;
    if (h[0] != 'K' || h[1] != 'M' || h[2] != 'Z' || h[3] != 'C') return 0;
    if (kmz_crc16(h, KMZ_SLOT_HEADER_SIZE - 2u, KMZ_CRC16_INIT) != u16(h + 14)) return 0;
    info->generation = u32(h + 4);
    info->format = u16(h + 8);
    info->length = u16(h + 10);
    info->record_crc = u16(h + 12);
    if (info->generation == 0xFFFFFFFFu || info->length > KMZ_STORAGE_CAPACITY(nvm)) return 0;
    if (kmz_storage_crc(nvm, base + KMZ_SLOT_HEADER_SIZE, info->length, &crc)) return -1;
    info->valid = crc == info->record_crc;
    return 0;
}

int kmz_storage_active(const kmz_nvm *nvm, kmz_slot_info *info)
{
    kmz_slot_info a, b;
    if (kmz_storage_parse(nvm, 0, &a) || kmz_storage_parse(nvm, 1, &b)) {
        info->valid = 0;
        return -1;
    }
    if (a.valid && b.valid) *info = a.generation >= b.generation ? a : b;
    else *info = a.valid ? a : b;
    return 0;
}

static int blank(const kmz_nvm *nvm, uint32_t address, uint32_t length)
{
    uint8_t chunk[CHUNK];
    uint32_t done = 0;
    uint16_t n, i;
    while (done < length) {
        n = (uint16_t)(length - done > CHUNK ? CHUNK : length - done);
        if (nvm->read(nvm->ctx, address + done, chunk, n)) return -1;
        for (i = 0; i < n; i++) {
            if (chunk[i] != 0xFFu) return 0;
        }
        done += n;
    }
    return 1;
}

int kmz_storage_erase(const kmz_nvm *nvm, uint32_t address, uint32_t length)
{
    uint32_t page = address - address % nvm->page_size, end = address + length;
    int state;
    for (; page < end; page += nvm->page_size) {
        /* slow rewritable memory (an EEPROM writing in the background): no blank check, whose read would
         * wait for every write queued before it (a COMMIT's header); the port skips a byte that holds 0xFF */
        state = nvm->busy && nvm->rewritable ? 0 : blank(nvm, page, nvm->page_size);
        if (state < 0) return -1;
        if (!state && nvm->erase_page(nvm->ctx, page)) return -1;
    }
    return 0;
}

int kmz_storage_retire(const kmz_nvm *nvm, uint8_t slot)
{
    /* the magic's first byte erased is enough; a page is the least an erase can do */
    return kmz_storage_erase(nvm, KMZ_STORAGE_SLOT(nvm, slot), 1);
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

/* A log entry: a 24-bit counter and its CRC-8, so a torn (half-programmed) entry is recognised. */
#define ENTRY 4u
static uint32_t entry_size(const kmz_nvm *nvm) { return nvm->word_size > ENTRY ? nvm->word_size : ENTRY; }

int kmz_storage_boot(const kmz_nvm *nvm, uint32_t *boot_counter)
{
    uint8_t e[KMZ_MAX_WORD];
    uint32_t size = entry_size(nvm), count = nvm->log_size / size, i, best = 0, next, value, top = 0;
    int found = 0;
    for (i = 0; i < count; i++) {
        if (nvm->read(nvm->ctx, KMZ_STORAGE_LOG(nvm) + i * size, e, ENTRY)) return -1;
        if (kmz_crc8_smbus(e, 3, 0) != e[3] || (e[0] & e[1] & e[2]) == 0xFFu) continue;
        value = (uint32_t)e[0] | ((uint32_t)e[1] << 8) | ((uint32_t)e[2] << 16);
        if (!found || value > top) { top = value; best = i; found = 1; }
    }
    next = found ? (best + 1u) % count : 0u;
    value = found ? (top + 1u) & 0xFFFFFFu : 1u;
    if (value == 0) value = 1;
    if (!nvm->rewritable && ((next * size) % nvm->page_size) == 0) {
        /* the log wraps into a page: it holds older entries only, the newest is in another page */
        if (kmz_storage_erase(nvm, KMZ_STORAGE_LOG(nvm) + next * size, nvm->page_size)) return -1;
    }
    for (i = 0; i < size; i++) e[i] = 0xFF;
    e[0] = (uint8_t)value; e[1] = (uint8_t)(value >> 8); e[2] = (uint8_t)(value >> 16);
    e[3] = kmz_crc8_smbus(e, 3, 0);
    if (nvm->program(nvm->ctx, KMZ_STORAGE_LOG(nvm) + next * size, e, (uint16_t)size)) return -1;
    *boot_counter = value;
    return 0;
}
