/*
 * The firmware on the host: the portable board code over a simulated hardware layer, serving
 * the protocol on a pseudo-terminal. The first stdout line is the pty's path (pass it to
 * --port); then it serves until killed. The simulated sensor: a KMZ52 at its nominal
 * sensitivity in a 48 A/m field at 67 deg inclination, heading 0 (or argv[1] degrees), with
 * bridge offsets, compensation coils and flip state; no noise. With --stdin, lines "heading DEG" on
 * stdin turn it (each answered "ok" on stdout), so a simulated turntable can drive a station run.
 */
#define _DEFAULT_SOURCE
#define _XOPEN_SOURCE 600
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/select.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "kmz_board.h"
#include "sim_hal.h"

static volatile sig_atomic_t stop = 0;
static void on_signal(int sig) { (void)sig; stop = 1; }

/* --stdin: one "heading DEG" line at a time turns the simulated sensor; 0 once stdin has ended */
static int read_control(sim_hw *hw, char *line, size_t *used, size_t size)
{
    ssize_t n = read(STDIN_FILENO, line + *used, size - 1u - *used);
    char *end;
    if (n <= 0) return n < 0 && (errno == EAGAIN || errno == EINTR);
    *used += (size_t)n;
    line[*used] = '\0';
    while ((end = strchr(line, '\n')) != NULL) {
        double deg;
        *end = '\0';
        if (sscanf(line, "heading %lf", &deg) == 1) {
            sim_hal_set_heading(hw, deg);
            printf("ok\n");
        } else {
            printf("error expected: heading DEG\n");
        }
        fflush(stdout);
        *used -= (size_t)(end + 1 - line);
        memmove(line, end + 1, *used + 1u);
    }
    if (*used == size - 1u) *used = 0; /* a line longer than any command: dropped */
    return 1;
}

int main(int argc, char **argv)
{
    static sim_hw hw;
    static kmz_board board;
    kmz_hal hal;
    kmz_board_config cfg;
    struct termios raw;
    int slave;
    uint8_t buffer[4096];
    char control[128];
    size_t control_used = 0;
    int control_open = 0;
    double heading = 0.0;
    for (int i = 1; i < argc; i++) {
        if (strcmp(argv[i], "--stdin") == 0) control_open = 1;
        else heading = atof(argv[i]);
    }
    sim_hal_setup(&hw, &hal, &cfg, heading);
    hw.master = posix_openpt(O_RDWR | O_NOCTTY);
    if (hw.master < 0 || grantpt(hw.master) || unlockpt(hw.master)) {
        perror("pty");
        return 1;
    }
    slave = open(ptsname(hw.master), O_RDWR | O_NOCTTY); /* kept open: the master never reads EIO */
    tcgetattr(slave, &raw);
    cfmakeraw(&raw);
    tcsetattr(slave, TCSANOW, &raw);
    fcntl(hw.master, F_SETFL, O_NONBLOCK);
    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);
    kmz_board_init(&board, &hal, &cfg);
    printf("%s\n", ptsname(hw.master));
    fflush(stdout);
    while (!stop) {
        fd_set fds;
        struct timeval tv = {0, 1000};
        ssize_t n;
        FD_ZERO(&fds);
        FD_SET(hw.master, &fds);
        if (control_open) FD_SET(STDIN_FILENO, &fds);
        if (select(hw.master + 1, &fds, NULL, NULL, &tv) > 0) {
            if (FD_ISSET(hw.master, &fds)) {
                n = read(hw.master, buffer, sizeof buffer);
                if (n > 0) kmz_board_receive(&board, buffer, (size_t)n);
            }
            if (control_open && FD_ISSET(STDIN_FILENO, &fds))
                control_open = read_control(&hw, control, &control_used, sizeof control);
        }
        kmz_board_poll(&board);
    }
    close(slave);
    close(hw.master);
    return 0;
}
