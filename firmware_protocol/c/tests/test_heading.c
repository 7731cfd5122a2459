#define _DEFAULT_SOURCE
/* The fixed-point heading against the Python float reference, and the CORDIC over the full circle. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "kmz_heading.h"

static char text[1 << 17];

static int load(const char *dir, const char *name)
{
    char path[1024];
    FILE *f;
    size_t n;
    snprintf(path, sizeof path, "%s/%s", dir, name);
    f = fopen(path, "rb");
    if (!f) {
        fprintf(stderr, "cannot open %s\n", path);
        return -1;
    }
    n = fread(text, 1, sizeof text - 1, f);
    fclose(f);
    text[n] = 0;
    return 0;
}

/* A record's hex at p (up to the closing quote) into out; returns its length in bytes. */
static uint32_t hex_record(const char *p, uint8_t *out, uint32_t size)
{
    uint32_t n = 0;
    unsigned v;
    while (n < size && p[2 * n] != '"' && sscanf(p + 2 * n, "%2x", &v) == 1) out[n++] = (uint8_t)v;
    return n;
}

/* vectors/records.json: every record format of PROTOCOL.md 5.1 and records a reader refuses, each with
 * what a reader of open-loop readings does: "loads", "refuses_mode" (a feedback record) or "refuses". */
static int records_are_read_by_their_format(const char *dir, int *cases)
{
    static const char *const KEY = "\"record\": \"", *const READER = "\"open_loop_reader\": \"";
    const char *p;
    uint8_t record[1024];
    uint32_t length;
    kmz_calibration cal;
    int bad = 0, got;
    if (load(dir, "records.json")) return 1;
    for (p = strstr(text, KEY); p != NULL; p = strstr(p, KEY)) {
        p += strlen(KEY);
        length = hex_record(p, record, sizeof record);
        p = strstr(p, READER);
        if (p == NULL) return bad + 1;
        p += strlen(READER);
        got = kmz_calibration_load(record, length, &cal);
        if (strncmp(p, "loads\"", 6) == 0 ? got != KMZ_CAL_LOADED
            : strncmp(p, "refuses_mode\"", 13) == 0 ? got != KMZ_CAL_OTHER_MODE : got == KMZ_CAL_LOADED) {
            fprintf(stderr, "records.json case %d (%u bytes): loader says %d, the vector %.12s\n", *cases,
                    (unsigned)length, got, p);
            bad++;
        }
        (*cases)++;
    }
    return bad;
}

/* The arithmetic binary64 decoder (for a 4-byte double) against the host's own binary64 bits. */
static int by_hand_decodes(void)
{
    static const double values[] = {0.0, 1.0, -2.5, 0.1, 48.0, -1e-3, 3.141592653589793, 1e300, -7.25e-200, 65536.5};
    uint8_t raw[8];
    uint64_t bits;
    double got, nan_bits, inf_bits;
    size_t i, k;
    int bad = 0;
    for (i = 0; i < sizeof values / sizeof values[0]; i++) {
        memcpy(&bits, &values[i], 8);
        for (k = 0; k < 8; k++) raw[k] = (uint8_t)(bits >> (8 * k));
        got = kmz_f64_by_hand(raw);
        if (got != values[i]) {
            fprintf(stderr, "binary64 by hand: %.17g read as %.17g\n", values[i], got);
            bad++;
        }
    }
    memset(raw, 0, 8); raw[6] = 0xF8; raw[7] = 0x7F; /* a quiet NaN: "no declination" in a record */
    nan_bits = kmz_f64_by_hand(raw);
    raw[6] = 0xF0; raw[7] = 0xFF; /* minus infinity */
    inf_bits = kmz_f64_by_hand(raw);
    if (nan_bits == nan_bits || !(inf_bits < -1e308)) {
        fprintf(stderr, "binary64 by hand: NaN or infinity misread\n");
        bad++;
    }
    return bad;
}

int main(int argc, char **argv)
{
    const char *dir = argc > 1 ? argv[1] : "../vectors";
    const char *p;
    double worst = 0.0, worst_cordic = 0.0, a, ref, got, d;
    int cases = 0, points = 0, failures = 0;
    long xs[200], ys[200];
    int i, n;
    int record_cases = 0;
    failures += records_are_read_by_their_format(dir, &record_cases);
    if (load(dir, "heading.json")) {
        return 2;
    }
    for (a = -180.0; a <= 180.0; a += 0.01) { /* CORDIC against double atan2, full circle */
        int32_t x = (int32_t)lround(1e6 * cos(a * M_PI / 180.0)), y = (int32_t)lround(1e6 * sin(a * M_PI / 180.0));
        got = kmz_cordic_atan2_q16(y, x) / 65536.0;
        d = fabs(fmod(got - atan2(y, x) * 180.0 / M_PI + 540.0, 360.0) - 180.0);
        if (d > worst_cordic) worst_cordic = d;
    }
    p = text;
    while ((p = strstr(p, "\"record\": \"")) != NULL) {
        uint8_t record[1024];
        uint32_t length;
        kmz_calibration cal;
        p += strlen("\"record\": \"");
        length = hex_record(p, record, sizeof record);
        if (kmz_calibration_load(record, length, &cal) != KMZ_CAL_LOADED) {
            fprintf(stderr, "case %d: record refused\n", cases);
            failures++;
        }
        p = strstr(p, "\"readings_milli\": [") + strlen("\"readings_milli\": [");
        n = 0;
        while (n < 200) {
            char *end;
            while (*p == ' ' || *p == '\n' || *p == ',') p++;
            if (*p == ']') break;
            p++; /* [ */
            xs[n] = strtol(p, &end, 10);
            p = end;
            while (*p == ',' || *p == ' ' || *p == '\n') p++;
            ys[n] = strtol(p, &end, 10);
            p = strchr(end, ']') + 1;
            n++;
        }
        p = strstr(p, "\"heading_deg\": [") + strlen("\"heading_deg\": [");
        for (i = 0; i < n; i++) {
            char *end;
            ref = strtod(p, &end);
            p = end + 1;
            got = kmz_heading_q16(&cal, (int32_t)xs[i], (int32_t)ys[i]) / 65536.0;
            d = fabs(fmod(got - ref + 540.0, 360.0) - 180.0);
            if (d > worst) worst = d;
            points++;
        }
        cases++;
    }
    printf("%d records read by their format; %d calibrations, %d readings: fixed-point heading worst %.4f deg "
           "(limit 0.05); CORDIC worst %.4f deg (limit 0.01)\n", record_cases, cases, points, worst, worst_cordic);
    if (record_cases < 10 || cases < 4 || points < 100 || worst > 0.05 || worst_cordic > 0.01) failures++;
    failures += by_hand_decodes();
    return failures ? 1 : 0;
}
