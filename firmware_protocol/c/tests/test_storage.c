/* Storage over flash as it is: the boot counter log and calibration writes, held to the flash rules
 * (page erase, each word programmed once per erase) by the RAM flash model, which refuses the rest. */
#include <stdio.h>
#include <string.h>

#include "flash_model.h"
#include "kmz_board.h"
#include "sim_hal.h"

static int failures = 0, checks = 0;
#define CHECK(cond, ...) do { checks++; if (!(cond)) { failures++; fprintf(stderr, __VA_ARGS__); \
    fprintf(stderr, "\n"); } } while (0)

static uint16_t run(kmz_board *b, uint8_t type, const uint8_t *p, uint16_t n, uint8_t *reply, uint8_t *error)
{
    uint16_t detail;
    return kmz_board_execute(b, type, p, n, reply, error, &detail);
}

static uint16_t crc(const uint8_t *d, uint16_t n) { return kmz_crc16(d, n, KMZ_CRC16_INIT); }

int main(void)
{
    static sim_hw hw;
    static kmz_board board;
    static uint8_t reply[KMZ_MAX_PAYLOAD], record[1008], req[520];
    kmz_hal hal;
    kmz_board_config cfg;
    uint32_t i, boot, erases_before;
    uint16_t n, off, chunk;
    uint8_t error;

    sim_hal_setup(&hw, &hal, &cfg, 0.0);
    /* the boot counter: one log entry a boot, through both log pages and round again */
    for (i = 1; i <= 1300; i++) {
        CHECK(kmz_storage_boot(&hal.nvm, &boot) == 0 && boot == i, "boot %u: counter %u", (unsigned)i, (unsigned)boot);
    }
    CHECK(hw.flash.refused == 0, "the boot log broke a flash rule %u times", (unsigned)hw.flash.refused);
    erases_before = hw.flash.operations;
    (void)erases_before;

    kmz_board_init(&board, &hal, &cfg);
    CHECK(board.boot_counter == 1301, "the board reads the log: %u", (unsigned)board.boot_counter);
    for (i = 0; i < sizeof record; i++) record[i] = (uint8_t)(i * 7u + 3u);
    /* a record in chunks that end mid-word, a chunk resent, then committed; then a second record */
    for (i = 0; i < 2; i++) {
        uint16_t length = i ? 1008 : 353;
        req[0] = (uint8_t)length; req[1] = (uint8_t)(length >> 8);
        req[2] = (uint8_t)crc(record, length); req[3] = (uint8_t)(crc(record, length) >> 8);
        req[4] = 1; req[5] = 0;
        run(&board, 0x0D, req, 6, reply, &error);
        CHECK(error == 0, "BEGIN: error %u", error);
        for (off = 0; off < length; off = (uint16_t)(off + chunk)) {
            chunk = (uint16_t)((uint16_t)(length - off) < 37u ? (uint16_t)(length - off) : 37u);
            req[0] = (uint8_t)off; req[1] = (uint8_t)(off >> 8);
            memcpy(req + 2, record + off, chunk);
            run(&board, 0x0E, req, (uint16_t)(2u + chunk), reply, &error);
            CHECK(error == 0, "DATA at %u: error %u", off, error);
            if (off == 74) { /* the same chunk again: accepted, not programmed twice */
                run(&board, 0x0E, req, (uint16_t)(2u + chunk), reply, &error);
                CHECK(error == 0, "a resent chunk: error %u", error);
                req[2] ^= 1; /* a resend that differs is refused */
                run(&board, 0x0E, req, (uint16_t)(2u + chunk), reply, &error);
                CHECK(error == 10, "a resent chunk that differs: error %u, expected WRITE_SEQUENCE", error);
                req[2] ^= 1;
            }
        }
        run(&board, 0x0F, req, 0, reply, &error);
        CHECK(error == 0, "COMMIT %u: error %u", (unsigned)i, error);
        for (off = 0; off < length; off = (uint16_t)(off + 100u)) {
            chunk = (uint16_t)((uint16_t)(length - off) < 100u ? (uint16_t)(length - off) : 100u);
            req[0] = (uint8_t)off; req[1] = (uint8_t)(off >> 8); req[2] = (uint8_t)chunk; req[3] = 0;
            n = run(&board, 0x0C, req, 4, reply, &error);
            CHECK(error == 0 && n == 2u + chunk && memcmp(reply + 2, record + off, chunk) == 0, "read back at %u", off);
        }
    }
    CHECK(hw.flash.refused == 0, "calibration writes broke a flash rule %u times", (unsigned)hw.flash.refused);
    /* a failing memory is answered STORAGE_ERROR and the active record stays */
    hw.flash.fail_after = hw.flash.operations + 2u;
    req[0] = 10; req[1] = 0; req[2] = 0; req[3] = 0; req[4] = 1; req[5] = 0;
    run(&board, 0x0D, req, 6, reply, &error);
    CHECK(error == 8, "BEGIN on a failing memory: error %u, expected STORAGE_ERROR", error);
    hw.flash.fail_after = 0;
    req[0] = 0; req[1] = 0; req[2] = 16; req[3] = 0;
    n = run(&board, 0x0C, req, 4, reply, &error);
    CHECK(error == 0 && memcmp(reply + 2, record, 16) == 0, "the record after a failed write");
    printf("%d checks, %d failed\n", checks, failures);
    return failures ? 1 : 0;
}
