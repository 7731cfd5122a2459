/* The simulated hardware layer of the host builds (the pty firmware and the C tests). */
#ifndef SIM_HAL_H
#define SIM_HAL_H

#include "flash_model.h"
#include "kmz_board.h"

/* the same flash geometry as the Cortex-M3 port: 1 KiB pages, 4-byte words, 1 KiB slots, a two-page boot log */
#define SIM_PAGE 1024u
#define SIM_NVM_SIZE (5u * SIM_PAGE)

typedef struct {
    int master; /* where send() writes; -1: nowhere (tests) */
    double field[3]; /* A/m, board frame */
    double offset_mv_per_v[3];
    int magnetisation[3];
    int32_t dac[3];
    uint8_t nvm[SIM_NVM_SIZE + 8u];
    kmz_flash_model flash;
} sim_hw;

void sim_hal_setup(sim_hw *hw, kmz_hal *hal, kmz_board_config *cfg, double heading_deg);
/* turn the simulated board: the horizontal field (48 A/m at 67 deg inclination) seen at this heading */
void sim_hal_set_heading(sim_hw *hw, double heading_deg);

#endif
