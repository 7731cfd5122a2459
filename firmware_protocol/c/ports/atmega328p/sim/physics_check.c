/*
 * The runner's physics (physics.c) on its own, for the shared vectors: one case a line on stdin,
 *   KEY V [V ...]; KEY V ...; axis A
 * KEY a truth or environment name (physics.h), or magnetisation M M M, coil_current_ma I I I, field X Y Z;
 * it starts from the runner's default board, noise off. It prints the pre-amp output, volts, and the
 * ADS1220's code at +/-2.048 V (24 bits), one line a case; "error ..." for a line it cannot read.
 */
#define _DEFAULT_SOURCE
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "physics.h"

static int clause(kmz_physics *m, char *text, int *axis)
{
    char *key = strtok(text, " \t\r\n"), *word, *end;
    double v[9];
    int n = 0, i;
    if (!key) return 0;
    while ((word = strtok(NULL, " \t\r\n")) != NULL) {
        if (n == 9) return -1;
        v[n++] = strtod(word, &end);
        if (*end) return -1;
    }
    if (strcmp(key, "axis") == 0 && n == 1) { *axis = (int)v[0]; return *axis >= 0 && *axis < 3 ? 0 : -1; }
    if (strcmp(key, "magnetisation") == 0 && n == 3) {
        for (i = 0; i < 3; i++) m->magnetisation[i] = v[i] < 0 ? -1 : 1;
        return 0;
    }
    if (strcmp(key, "coil_current_ma") == 0 && n == 3) { memcpy(m->coil_current_ma, v, sizeof m->coil_current_ma); return 0; }
    if (strcmp(key, "field") == 0 && n == 3) {
        memcpy(m->env.field_a_per_m, v, sizeof m->env.field_a_per_m);
        m->env.field_override = 1;
        return 0;
    }
    return kmz_physics_set(m, key, v, n);
}

int main(void)
{
    char line[4096];
    while (fgets(line, sizeof line, stdin)) {
        kmz_physics m;
        char *parts[64], *p;
        int n = 0, i, axis = -1, bad = 0;
        double volts, code;
        kmz_physics_default(&m);
        for (p = strtok(line, ";"); p && n < 64; p = strtok(NULL, ";")) parts[n++] = p;
        for (i = 0; i < n && !bad; i++) bad = clause(&m, parts[i], &axis) != 0; /* strtok restarts per clause */
        if (bad || axis < 0) {
            printf("error case %s\n", bad ? "has a key or number this checker does not take" : "names no axis");
            continue;
        }
        m.p.noise_a_per_m = 0.0;
        volts = kmz_physics_preamp_v(&m, axis, 0);
        code = rint(volts / (2.048 / 8388608.0));
        if (code > 8388607.0) code = 8388607.0;
        if (code < -8388608.0) code = -8388608.0;
        printf("%.17g %.0f\n", volts, code);
    }
    return 0;
}
