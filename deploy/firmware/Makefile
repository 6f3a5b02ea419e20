# convoy robot firmware (ATmega328P) and its simavr harness.
#
#   make                      firmware for the default profile: build/default/convoy-fw.{elf,hex}
#   make PROFILE=paper        the paper's robot: 2 counts/rev single channel, E every 40 counts
#   make size                 flash and RAM use (avr-size), checked against the chip's limits
#   make harness              build/mcu-harness: the firmware in the loop (libsimavr)
#   make flash PORT=/dev/ttyUSB0   program an Uno/Nano through its bootloader (avrdude)
#
# Any config.h value can be given on the command line: make TICKS_PER_REV=1024 COMPASS=2.

MCU      ?= atmega328p
F_CPU    ?= 16000000UL
PROFILE  ?= default
BUILD    ?= build

ifeq ($(PROFILE),paper)
TICKS_PER_REV ?= 2
ENCODER_QUAD  ?= 0
EVERY_TICKS   ?= 40
else ifneq ($(PROFILE),default)
$(error PROFILE must be default or paper, got $(PROFILE))
endif

CONFIG_VARS := TICKS_PER_REV ENCODER_QUAD EVERY_TICKS E_PERIOD_MS COMPASS HEADING_OFFSET_MDEG \
               OMEGA_FULL_MRAD MAX_WHEEL_MRAD CONTROL_MS KP KI REQUIRE_CHECKSUM BAUD DEBUG_HANG
DEFS := $(foreach v,$(CONFIG_VARS),$(if $($(v)),-D$(v)=$($(v))))

OUT      := $(BUILD)/$(PROFILE)
SRC      := $(wildcard src/*.c)
OBJ      := $(patsubst src/%.c,$(OUT)/%.o,$(SRC))
ELF      := $(OUT)/convoy-fw.elf

CC       := avr-gcc
OBJCOPY  := avr-objcopy
SIZE     := avr-size
CFLAGS   := -mmcu=$(MCU) -DF_CPU=$(F_CPU) $(DEFS) -Os -std=gnu11 -Wall -Wextra -Werror \
            -ffunction-sections -fdata-sections -flto
LDFLAGS  := -mmcu=$(MCU) -Os -flto -Wl,--gc-sections -lm
# The ATmega328P: 32 KiB flash less the 0.5 KiB optiboot bootloader, 2 KiB SRAM. Stack needs
# headroom beyond .data + .bss, so RAM is capped below the chip's 2048 bytes.
FLASH_MAX := 32256
RAM_MAX   := 1536

HOSTCC   ?= gcc
HARNESS  := $(BUILD)/mcu-harness
HFLAGS   := -O2 -std=gnu11 -Wall -Wextra -Werror $(shell pkg-config --cflags simavr 2>/dev/null) \
            -I/usr/include/simavr
HLIBS    := -lsimavr

.PHONY: all size harness flash clean

all: $(OUT)/convoy-fw.hex size

$(OUT)/%.o: src/%.c src/*.h Makefile | $(OUT)
	$(CC) $(CFLAGS) -c -o $@ $<

$(ELF): $(OBJ)
	$(CC) $(CFLAGS) -o $@ $^ $(LDFLAGS)

$(OUT)/convoy-fw.hex: $(ELF)
	$(OBJCOPY) -O ihex -R .eeprom $< $@

$(OUT):
	mkdir -p $@

size: $(ELF)
	@$(SIZE) -A $(ELF) | awk -v fmax=$(FLASH_MAX) -v rmax=$(RAM_MAX) ' \
	  $$1 == ".text" || $$1 == ".data" { flash += $$2 } \
	  $$1 == ".data" || $$1 == ".bss" || $$1 == ".noinit" { ram += $$2 } \
	  END { printf "convoy-fw $(PROFILE): flash %d of %d bytes, static RAM %d of %d bytes\n", \
	        flash, fmax, ram, rmax; if (flash > fmax || ram > rmax) { print "over the limit"; exit 1 } }'

harness: $(HARNESS)

$(HARNESS): harness/mcu_harness.c Makefile | $(BUILD)
	$(HOSTCC) $(HFLAGS) -o $@ $< $(HLIBS)

$(BUILD):
	mkdir -p $@

flash: $(OUT)/convoy-fw.hex
	avrdude -p $(MCU) -c arduino -P $(PORT) -b 115200 -U flash:w:$<:i

clean:
	rm -rf $(BUILD)
