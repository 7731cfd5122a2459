/*
 * The firmware on the host: the portable board code over a simulated hardware layer, serving
 * the protocol on a pseudo-terminal. The first stdout line is the pty's path (pass it to
 * --port); then it serves until killed. The simulated sensor: a KMZ52 at its nominal
 * sensitivity in a 48 A/m field at 67 deg inclination, heading 0 (or argv[1] degrees), with
 * bridge offsets, compensation coils and flip state; no noise.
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

int main(int argc, char **argv)
{
    static sim_hw hw;
    static kmz_board board;
    kmz_hal hal;
    kmz_board_config cfg;
    struct termios raw;
    int slave;
    uint8_t buffer[4096];
    sim_hal_setup(&hw, &hal, &cfg, argc > 1 ? atof(argv[1]) : 0.0);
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
        if (select(hw.master + 1, &fds, NULL, NULL, &tv) > 0) {
            n = read(hw.master, buffer, sizeof buffer);
            if (n > 0) kmz_board_receive(&board, buffer, (size_t)n);
        }
        kmz_board_poll(&board);
    }
    close(slave);
    close(hw.master);
    return 0;
}
