/* The runner's control endpoint (control.h). */
#define _DEFAULT_SOURCE
#include "control.h"

#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <netinet/in.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include "parts.h"

#define MAX_CLIENTS 4
#define LINE 512
#define IDLE_S 10.0 /* PROTOCOL.md 8 [R8-idle] */

static kmz_physics *phys;
static int listener = -1;
static struct {
    int fd;
    char line[LINE];
    size_t used;
    double last_s; /* when it last sent a byte */
} clients[MAX_CLIENTS];

static double wall_s(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + (double)t.tv_nsec * 1e-9;
}

static const char *ENV_KEYS[] = {"heading_deg", "pitch_deg", "roll_deg", "temperature_c", "magnet_a_per_m",
                                 "earth_field_a_per_m", "inclination_deg", "declination_deg", "sensitivity_scale"};
#define HELP "commands: ping | get KEY | set KEY VALUE | param KEY V [V ...] | field X Y Z | field none | describe | " \
             "truth | stats | fault adc silent|ok | help; keys: heading_deg, pitch_deg, roll_deg, temperature_c, " \
             "magnet_a_per_m, earth_field_a_per_m, inclination_deg, declination_deg, sensitivity_scale"

static double *env_key(const char *key)
{
    size_t i;
    double *fields[] = {&phys->env.heading_deg, &phys->env.pitch_deg, &phys->env.roll_deg, &phys->env.temperature_c,
                        &phys->env.magnet_a_per_m, &phys->env.earth_field_a_per_m, &phys->env.inclination_deg,
                        &phys->env.declination_deg, &phys->env.sensitivity_scale};
    for (i = 0; i < sizeof ENV_KEYS / sizeof ENV_KEYS[0]; i++) {
        if (strcmp(key, ENV_KEYS[i]) == 0) return fields[i];
    }
    return NULL;
}

static size_t vec(char *out, size_t size, const double *v, int n)
{
    size_t k = 0;
    int i;
    k += (size_t)snprintf(out + k, size - k, "[");
    for (i = 0; i < n && k < size; i++) k += (size_t)snprintf(out + k, size - k, "%s%.10g", i ? "," : "", v[i]);
    if (k < size) k += (size_t)snprintf(out + k, size - k, "]");
    return k;
}

static void describe(char *out, size_t size)
{
    const kmz_truth *p = &phys->p;
    size_t k = (size_t)snprintf(out, size, "ok {\"supply_v\":%.10g,\"offset_mv_per_v\":", p->supply_v);
#define FIELD(name, n) \
    if (k < size) k += (size_t)snprintf(out + k, size - k, ",\"" #name "\":"); \
    if (k < size) k += vec(out + k, size - k, (const double *)p->name, n)
    if (k < size) k += vec(out + k, size - k, p->offset_mv_per_v, 3);
    FIELD(offset_drift_uv_per_v_per_k, 3);
    FIELD(sensitivity_mv_per_v_per_ka_per_m, 3);
    FIELD(sensitivity_tempco_pct_per_k, 3);
    FIELD(preamp_gain, 3);
    FIELD(coil_field_factor_a_per_m_per_ma, 3);
    FIELD(coil_tempco_pct_per_k, 3);
    FIELD(sensor_directions, 9);
    FIELD(soft_iron, 9);
    FIELD(hard_iron_a_per_m, 3);
#undef FIELD
    if (k < size)
        snprintf(out + k, size - k, ",\"beta_deg\":%.10g,\"noise_a_per_m\":%.10g,\"linear_range_a_per_m\":%.10g,"
                 "\"saturation_a_per_m\":%.10g}", p->beta_deg, p->noise_a_per_m, p->linear_range_a_per_m,
                 p->saturation_a_per_m);
}

static void truth(char *out, size_t size)
{
    double h[3], along[3];
    int i;
    size_t k;
    kmz_physics_field_at_board(phys, h);
    for (i = 0; i < 3; i++) along[i] = kmz_physics_sensed_field(phys, i);
    k = (size_t)snprintf(out, size, "ok {\"field_at_board_a_per_m\":");
    if (k < size) k += vec(out + k, size - k, h, 3);
    if (k < size) k += (size_t)snprintf(out + k, size - k, ",\"field_along_sensors_a_per_m\":");
    if (k < size) k += vec(out + k, size - k, along, 3);
    if (k < size) k += (size_t)snprintf(out + k, size - k, ",\"coil_current_ma\":");
    if (k < size) k += vec(out + k, size - k, phys->coil_current_ma, 3);
    if (k < size)
        snprintf(out + k, size - k, ",\"temperature_c\":%.10g,\"heading_deg\":%.10g,\"pitch_deg\":%.10g,"
                 "\"roll_deg\":%.10g,\"magnetisation\":[%d,%d,%d]}", phys->env.temperature_c, phys->env.heading_deg,
                 phys->env.pitch_deg, phys->env.roll_deg, phys->magnetisation[0], phys->magnetisation[1],
                 phys->magnetisation[2]);
}

/* up to max numbers after the key; how many, or -1 when one is not a number */
static int numbers(char *rest, double *v, int max)
{
    int n = 0;
    char *word, *end;
    while ((word = strtok(rest, " \t")) != NULL) {
        rest = NULL;
        if (n == max) return -1;
        v[n] = strtod(word, &end);
        if (*end || !isfinite(v[n])) return -1;
        n++;
    }
    return n;
}

void control_command(const char *text, char *out, size_t size)
{
    char line[LINE], *cmd, *key;
    double v[9], *target;
    int n;
    parts_stats *st = parts_stats_get();
    snprintf(line, sizeof line, "%s", text);
    cmd = strtok(line, " \t");
    if (!cmd) { snprintf(out, size, "error empty command; %s", HELP); return; }
    if (strcmp(cmd, "ping") == 0) { snprintf(out, size, "ok pong"); return; }
    if (strcmp(cmd, "help") == 0) { snprintf(out, size, "ok %s", HELP); return; }
    if (strcmp(cmd, "describe") == 0) { describe(out, size); return; }
    if (strcmp(cmd, "truth") == 0) { truth(out, size); return; }
    if (strcmp(cmd, "stats") == 0) {
        snprintf(out, size, "ok {\"violations\":%lu,\"spi_bytes\":%lu,\"conversions\":%lu,\"dac_writes\":%lu,"
                 "\"flips\":%lu}", st->violations, st->spi_bytes, st->conversions, st->dac_writes, st->flips);
        return;
    }
    if (strcmp(cmd, "get") == 0) {
        key = strtok(NULL, " \t");
        if (!key || strtok(NULL, " \t")) { snprintf(out, size, "error usage: get KEY"); return; }
        target = env_key(key);
        if (!target) { snprintf(out, size, "error unknown key '%s'; %s", key, HELP); return; }
        snprintf(out, size, "ok %.10g", *target);
        return;
    }
    if (strcmp(cmd, "set") == 0) {
        key = strtok(NULL, " \t");
        n = key ? numbers(NULL, v, 1) : -1;
        if (!key || n != 1) { snprintf(out, size, "error usage: set KEY VALUE (VALUE a finite number)"); return; }
        target = env_key(key);
        if (!target) { snprintf(out, size, "error unknown key '%s'; %s", key, HELP); return; }
        *target = v[0];
        snprintf(out, size, "ok");
        return;
    }
    if (strcmp(cmd, "param") == 0) {
        key = strtok(NULL, " \t");
        n = key ? numbers(NULL, v, 9) : -1;
        if (!key || n < 1 || kmz_physics_set(phys, key, v, n)) {
            snprintf(out, size, "error usage: param KEY V [V ...], KEY one of describe's names with as many numbers");
            return;
        }
        snprintf(out, size, "ok");
        return;
    }
    if (strcmp(cmd, "field") == 0) {
        key = strtok(NULL, " \t");
        if (key && strcmp(key, "none") == 0 && !strtok(NULL, " \t")) {
            phys->env.field_override = 0;
            snprintf(out, size, "ok");
            return;
        }
        if (key) {
            v[0] = strtod(key, &cmd);
            n = *cmd || !isfinite(v[0]) ? -1 : numbers(NULL, v + 1, 2);
            if (n == 2) {
                memcpy(phys->env.field_a_per_m, v, sizeof phys->env.field_a_per_m);
                phys->env.field_override = 1;
                snprintf(out, size, "ok");
                return;
            }
        }
        snprintf(out, size, "error usage: field X Y Z (A/m, board frame) or field none");
        return;
    }
    if (strcmp(cmd, "fault") == 0) {
        key = strtok(NULL, " \t");
        cmd = strtok(NULL, " \t");
        if (key && cmd && strcmp(key, "adc") == 0 && (strcmp(cmd, "silent") == 0 || strcmp(cmd, "ok") == 0)) {
            st->adc_silent = strcmp(cmd, "silent") == 0;
            snprintf(out, size, "ok");
            return;
        }
        snprintf(out, size, "error usage: fault adc silent|ok");
        return;
    }
    snprintf(out, size, "error unknown command '%s'; %s", cmd, HELP);
}

int control_open(int port, kmz_physics *physics)
{
    struct sockaddr_in a;
    socklen_t len = sizeof a;
    int one = 1, i;
    phys = physics;
    for (i = 0; i < MAX_CLIENTS; i++) clients[i].fd = -1;
    listener = socket(AF_INET, SOCK_STREAM, 0);
    if (listener < 0) return -1;
    setsockopt(listener, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    memset(&a, 0, sizeof a);
    a.sin_family = AF_INET;
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    a.sin_port = htons((uint16_t)port);
    if (bind(listener, (struct sockaddr *)&a, sizeof a) || listen(listener, 4) ||
        getsockname(listener, (struct sockaddr *)&a, &len)) {
        close(listener);
        listener = -1;
        return -1;
    }
    fcntl(listener, F_SETFL, O_NONBLOCK);
    return ntohs(a.sin_port);
}

static void serve(int i)
{
    char answer[2048];
    char *nl;
    ssize_t n = recv(clients[i].fd, clients[i].line + clients[i].used, LINE - 1 - clients[i].used, 0);
    if (n == 0 || (n < 0 && errno != EAGAIN && errno != EWOULDBLOCK)) {
        close(clients[i].fd);
        clients[i].fd = -1;
        return;
    }
    if (n < 0) {
        if (wall_s() - clients[i].last_s > IDLE_S) { /* a client that hung never holds one of the few places */
            static const char idle[] = "error idle for 10 s: connection closed\n";
            send(clients[i].fd, idle, sizeof idle - 1, MSG_NOSIGNAL);
            close(clients[i].fd);
            clients[i].fd = -1;
        }
        return;
    }
    clients[i].last_s = wall_s();
    clients[i].used += (size_t)n;
    clients[i].line[clients[i].used] = 0;
    while ((nl = strchr(clients[i].line, '\n')) != NULL) {
        size_t rest;
        *nl = 0;
        if (nl > clients[i].line && nl[-1] == '\r') nl[-1] = 0;
        control_command(clients[i].line, answer, sizeof answer - 1);
        strcat(answer, "\n");
        if (send(clients[i].fd, answer, strlen(answer), MSG_NOSIGNAL) < 0) {
            close(clients[i].fd);
            clients[i].fd = -1;
            return;
        }
        rest = clients[i].used - (size_t)(nl + 1 - clients[i].line);
        memmove(clients[i].line, nl + 1, rest + 1);
        clients[i].used = rest;
    }
    if (clients[i].used == LINE - 1) { /* a line longer than any command */
        send(clients[i].fd, "error line too long\n", 20, MSG_NOSIGNAL);
        clients[i].used = 0;
    }
}

void control_poll(void)
{
    int i, fd;
    if (listener < 0) return;
    while ((fd = accept(listener, NULL, NULL)) >= 0) {
        for (i = 0; i < MAX_CLIENTS && clients[i].fd >= 0; i++) {
        }
        if (i == MAX_CLIENTS) { close(fd); continue; }
        fcntl(fd, F_SETFL, O_NONBLOCK);
        clients[i].fd = fd;
        clients[i].used = 0;
        clients[i].last_s = wall_s();
    }
    for (i = 0; i < MAX_CLIENTS; i++) {
        if (clients[i].fd >= 0) serve(i);
    }
}
