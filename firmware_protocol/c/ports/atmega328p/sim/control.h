/* The runner's control endpoint (PROTOCOL.md 8): TCP on 127.0.0.1, one line a command, "ok ..." or "error ...". */
#ifndef KMZ_SIM_CONTROL_H
#define KMZ_SIM_CONTROL_H

#include <stddef.h>

#include "physics.h"

/* listen on 127.0.0.1:port (0: any free one); the port, or -1 */
int control_open(int port, kmz_physics *physics);
/* serve what has arrived (non-blocking) */
void control_poll(void);
/* one command line to its answer (no newline); also the vector checker's and the tests' way in */
void control_command(const char *line, char *answer, size_t size);

#endif
