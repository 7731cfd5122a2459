/* A RAM-backed NOR flash that enforces page erase and single word programming (flash_model.h). */
#include <string.h>

#include "flash_model.h"

static uint16_t page_size, word_size; /* one flash per image */

/* 1: in range; 0: not (refused, the board's fault); -1: an injected failure (the memory's) */
static int allowed(kmz_flash_model *f, uint32_t address, uint32_t length)
{
    f->operations++;
    if (f->fail_after && f->operations > f->fail_after) return -1;
    return address < f->size && length <= f->size - address;
}

static int flash_read(void *ctx, uint32_t address, uint8_t *data, uint16_t length)
{
    kmz_flash_model *f = (kmz_flash_model *)ctx;
    int ok = allowed(f, address, length);
    if (ok <= 0) { f->refused += ok == 0; return -1; }
    memcpy(data, f->memory + address, length);
    return 0;
}

static int flash_erase_page(void *ctx, uint32_t address)
{
    kmz_flash_model *f = (kmz_flash_model *)ctx;
    int ok = allowed(f, address, page_size);
    if (ok < 0) return -1;
    if (!ok || address % page_size) { f->refused++; return -1; }
    memset(f->memory + address, 0xFF, page_size);
    return 0;
}

static int flash_program(void *ctx, uint32_t address, const uint8_t *data, uint16_t length)
{
    kmz_flash_model *f = (kmz_flash_model *)ctx;
    uint32_t i;
    int ok = allowed(f, address, length);
    if (ok < 0) return -1;
    if (!ok || address % word_size || length % word_size) { f->refused++; return -1; }
    for (i = 0; i < length; i++) {
        if (f->memory[address + i] != 0xFF) { f->refused++; return -1; } /* a word programmed twice: ECC forbids */
    }
    memcpy(f->memory + address, data, length);
    return 0;
}

void kmz_flash_model_init(kmz_flash_model *flash, uint8_t *memory, uint32_t size)
{
    static const uint8_t mark[8] = {'K', 'M', 'Z', 'F', 'L', 'A', 'S', 'H'};
    flash->memory = memory;
    flash->size = size - (uint32_t)sizeof mark; /* the last 8 bytes say the image was formatted (survives a reset) */
    flash->refused = flash->operations = flash->fail_after = 0;
    if (memcmp(memory + flash->size, mark, sizeof mark) != 0) {
        memset(memory, 0xFF, flash->size);
        memcpy(memory + flash->size, mark, sizeof mark);
    }
}

void kmz_flash_model_nvm(kmz_flash_model *flash, kmz_nvm *nvm, uint16_t page, uint8_t word, uint16_t slot_size,
                         uint16_t log_size)
{
    page_size = page;
    word_size = word;
    nvm->read = flash_read;
    nvm->erase_page = flash_erase_page;
    nvm->program = flash_program;
    nvm->busy = NULL;
    nvm->ctx = flash;
    nvm->page_size = page;
    nvm->word_size = word;
    nvm->rewritable = 0;
    nvm->slot_size = slot_size;
    nvm->log_size = log_size;
}
