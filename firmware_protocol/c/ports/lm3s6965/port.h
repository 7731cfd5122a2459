#ifndef KMZ_PORT_H
#define KMZ_PORT_H

#include <stdint.h>

#define STACK_PAINT 0xC5C5C5C5u

uint32_t port_stack_high_water(void); /* bytes of stack ever used, the boots before a RESET included */
void port_keep_stack_mark(void);      /* before a RESET: the mark so far outlives it (in .noinit) */

#endif
