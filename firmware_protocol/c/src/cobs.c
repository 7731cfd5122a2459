/* Consistent Overhead Byte Stuffing (PROTOCOL.md 2.1): no 0x00 inside a frame. */
#include "kmz_protocol.h"

size_t kmz_cobs_encode(const uint8_t *in, size_t length, uint8_t *out, size_t out_size)
{
    size_t read = 0, write = 1, code_at = 0;
    uint8_t code = 1;
    if (out_size < 1) {
        return 0;
    }
    while (read < length) {
        if (in[read] == 0) {
            out[code_at] = code;
            code_at = write++;
            code = 1;
        } else {
            if (write >= out_size) {
                return 0;
            }
            out[write++] = in[read];
            code++;
            if (code == 0xFF && read + 1 < length) { /* a full run; a new block only if data follows */
                out[code_at] = code;
                code_at = write++;
                code = 1;
            }
        }
        if (write > out_size) {
            return 0;
        }
        read++;
    }
    out[code_at] = code;
    return write;
}

long kmz_cobs_decode(const uint8_t *in, size_t length, uint8_t *out, size_t out_size)
{
    size_t read = 0, write = 0, i;
    uint8_t code;
    if (length == 0) {
        return -1;
    }
    while (read < length) {
        code = in[read];
        if (code == 0 || read + code > length) {
            return -1;
        }
        for (i = 1; i < code; i++) {
            if (in[read + i] == 0 || write >= out_size) {
                return -1;
            }
            out[write++] = in[read + i];
        }
        read += code;
        if (code != 0xFF && read < length) {
            if (write >= out_size) {
                return -1;
            }
            out[write++] = 0;
        }
    }
    return (long)write;
}
