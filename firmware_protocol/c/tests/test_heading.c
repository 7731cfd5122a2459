#define _DEFAULT_SOURCE
/* The fixed-point heading against the Python float reference, and the CORDIC over the full circle. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "kmz_heading.h"

static char text[1 << 17];

static int load(const char *dir)
{
    char path[1024];
    FILE *f;
    size_t n;
    snprintf(path, sizeof path, "%s/heading.json", dir);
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

int main(int argc, char **argv)
{
    const char *dir = argc > 1 ? argv[1] : "../vectors";
    const char *p;
    double worst = 0.0, worst_cordic = 0.0, a, ref, got, d;
    int cases = 0, points = 0, failures = 0;
    long xs[200], ys[200];
    int i, n;
    if (load(dir)) {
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
        uint8_t record[352];
        kmz_calibration cal;
        unsigned v;
        p += strlen("\"record\": \"");
        for (i = 0; i < 352; i++) {
            sscanf(p + 2 * i, "%2x", &v);
            record[i] = (uint8_t)v;
        }
        if (kmz_calibration_load(record, sizeof record, &cal) != 0) {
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
    printf("%d calibrations, %d readings: fixed-point heading worst %.4f deg (limit 0.05); CORDIC worst %.4f deg "
           "(limit 0.01)\n", cases, points, worst, worst_cordic);
    if (cases < 4 || points < 100 || worst > 0.05 || worst_cordic > 0.01) failures++;
    return failures ? 1 : 0;
}
