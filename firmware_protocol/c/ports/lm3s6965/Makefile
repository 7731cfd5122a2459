# The board firmware for QEMU's lm3s6965evb:  make -C firmware_protocol/c/ports/lm3s6965 [BUILD=dir]
BUILD ?= build
.DEFAULT_GOAL := all
C := ../..
CC := arm-none-eabi-gcc
SIZE := arm-none-eabi-size
MAX_PAYLOAD ?= 1024
CFLAGS := -mcpu=cortex-m3 -mthumb -Os -g -std=c99 -ffunction-sections -fdata-sections -fstack-usage -fcallgraph-info=su -MMD -MP \
          -Wall -Wextra -Wpedantic -Wshadow -Wconversion -Werror -DKMZ_MAX_PAYLOAD=$(MAX_PAYLOAD)u \
          -I$(C)/include -I../common -I. $(EXTRA_CFLAGS)
LDFLAGS := -nostartfiles -Wl,--gc-sections -Wl,-T,link.ld -Wl,-Map,$(BUILD)/kmz_lm3s6965.map --specs=nano.specs \
           --specs=nosys.specs
PORTABLE := crc.c cobs.c frame.c storage.c board.c
SRC := $(addprefix $(C)/src/,$(PORTABLE)) ../common/flash_model.c ../common/sensor_model.c startup.c main.c
OBJ := $(addprefix $(BUILD)/,$(notdir $(SRC:.c=.o)))
# compiled with this toolchain's warnings as errors too, not linked (this board has no I2C, reports no heading)
CHECKED := $(BUILD)/i2c.o $(BUILD)/heading.o
# header changes rebuild through the .d files; after a change of MAX_PAYLOAD or EXTRA_CFLAGS: make clean
$(OBJ): Makefile
vpath %.c $(C)/src ../common .

all: $(CHECKED) $(BUILD)/kmz_lm3s6965.elf

$(BUILD)/%.o: %.c | $(BUILD)
	$(CC) $(CFLAGS) -c $< -o $@

$(BUILD)/kmz_lm3s6965.elf: $(OBJ) link.ld
	$(CC) $(CFLAGS) $(LDFLAGS) $(OBJ) -o $@
	$(SIZE) -A $@ > $(BUILD)/size.txt

$(BUILD):
	mkdir -p $@

-include $(OBJ:.o=.d) $(CHECKED:.o=.d)

clean:
	rm -rf $(BUILD)
.PHONY: all clean
