/* The simulated hardware layer of the host builds (the pty firmware and the C tests). */
#ifndef SIM_HAL_H
#define SIM_HAL_H

#include "kmz_board.h"

typedef struct {
    int master; /* where send() writes; -1: nowhere (tests) */
    double field[3]; /* A/m, board frame */
    double offset_mv_per_v[3];
    int magnetisation[3];
    int32_t dac[3];
    uint8_t nvm[KMZ_STORAGE_SIZE + 64];
} sim_hw;

void sim_hal_setup(sim_hw *hw, kmz_hal *hal, kmz_board_config *cfg, double heading_deg);

#endif
