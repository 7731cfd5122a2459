# The board firmware for an ATmega328P, and its simavr runner:  make -C firmware_protocol/c/ports/atmega328p [BUILD=dir]
BUILD ?= build
.DEFAULT_GOAL := all
C := ../..
CC := avr-gcc
SIZE := avr-size
MAX_PAYLOAD ?= 140
CFLAGS := -mmcu=atmega328p -DF_CPU=16000000UL -Os -g -std=c99 -ffunction-sections -fdata-sections -fstack-usage -MMD -MP \
          -fno-tree-switch-conversion \
          -Wall -Wextra -Wpedantic -Wshadow -Wconversion -Werror -DKMZ_MAX_PAYLOAD=$(MAX_PAYLOAD)u \
          -I$(C)/include -I. $(EXTRA_CFLAGS)
LDFLAGS := -Wl,--gc-sections -Wl,-Map,$(BUILD)/kmz_atmega328p.map
PORTABLE := crc.c cobs.c frame.c storage.c board.c i2c.c
SRC := $(addprefix $(C)/src/,$(PORTABLE)) frontend.c twi_target.c main.c
OBJ := $(addprefix $(BUILD)/,$(notdir $(SRC:.c=.o)))
# compiled with this toolchain's warnings as errors too, not linked: the board reports no heading
CHECKED := $(BUILD)/heading.o
# header changes rebuild through the .d files; after a change of MAX_PAYLOAD or EXTRA_CFLAGS: make clean
$(OBJ): Makefile
vpath %.c $(C)/src .

all: $(CHECKED) $(BUILD)/kmz_atmega328p.elf $(BUILD)/kmz_atmega328p.hex $(BUILD)/kmz_simavr $(BUILD)/kmz_physics_check

$(BUILD)/%.o: %.c | $(BUILD)
	$(CC) $(CFLAGS) -c $< -o $@

$(BUILD)/kmz_atmega328p.elf: $(OBJ)
	$(CC) $(CFLAGS) $(LDFLAGS) $(OBJ) -o $@
	$(SIZE) -A $@ > $(BUILD)/size.txt

# the image a user flashes (README.md, "Flash an Uno"), and the one the tests run
$(BUILD)/kmz_atmega328p.hex: $(BUILD)/kmz_atmega328p.elf
	avr-objcopy -O ihex -R .eeprom $< $@

# the runner is a host program over Debian's libsimavr (libsimavr-dev): the parts at their pins, the physics behind
SIM := sim/kmz_simavr.c sim/parts.c sim/control.c sim/physics.c sim/twi.c
SIM_CFLAGS := -O2 -std=c99 -Wall -Wextra -Wshadow -Werror
$(BUILD)/kmz_simavr: $(SIM) sim/parts.h sim/control.h sim/physics.h sim/twi.h | $(BUILD)
	cc $(SIM_CFLAGS) -o $@ $(SIM) -lsimavr -lm
# the physics alone, for the vectors that pin it to mocks/physics.py
$(BUILD)/kmz_physics_check: sim/physics_check.c sim/physics.c sim/physics.h | $(BUILD)
	cc $(SIM_CFLAGS) -o $@ sim/physics_check.c sim/physics.c -lm

$(BUILD):
	mkdir -p $@

-include $(OBJ:.o=.d) $(CHECKED:.o=.d)

clean:
	rm -rf $(BUILD)
.PHONY: all clean
