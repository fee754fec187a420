# ESU switch firmware for the Arduino UNO (ATmega328P, 16 MHz).
#   make                 esu.elf / esu.hex                  framed protocol, 115200 baud
#   make COMPAT=1        esu-compat.elf / esu-compat.hex    reference R/H/L protocol, 57600 baud
#   make TEST_HOOKS=1    esu-testhooks.elf                  adds HANG (emulator tests only)
#   make COMPAT=1 EXTRA_CFLAGS=-DCOMPAT_COAG=1              compat build driving COAG
#   make flash PORT=/dev/ttyACM0 [COMPAT=1]                 avrdude, Optiboot at 115200
MCU     ?= atmega328p
F_CPU   ?= 16000000UL
CC      := avr-gcc
OBJCOPY := avr-objcopy
SIZE    := avr-size
CFLAGS  := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Os -std=gnu11 -Wall -Wextra -Werror \
           -ffunction-sections -fdata-sections -g
CFLAGS  += $(EXTRA_CFLAGS)
LDFLAGS := -mmcu=$(MCU) -Wl,--gc-sections

ifeq ($(COMPAT),1)
  NAME    := esu-compat
  SOURCES := esu.c compat.c
  CFLAGS  += -DESU_COMPAT=1 -DESU_BAUD=57600UL
else ifeq ($(TEST_HOOKS),1)
  NAME    := esu-testhooks
  SOURCES := esu.c proto.c
  CFLAGS  += -DESU_TEST_HOOKS=1
else
  NAME    := esu
  SOURCES := esu.c proto.c
endif

BUILD   := build/$(NAME)
OBJECTS := $(SOURCES:%.c=$(BUILD)/%.o)

.PHONY: all clean flash size
all: $(NAME).hex

$(BUILD)/%.o: %.c esu.h Makefile | $(BUILD)
	$(CC) $(CFLAGS) -c $< -o $@

$(BUILD):
	mkdir -p $@

$(NAME).elf: $(OBJECTS)
	$(CC) $(LDFLAGS) $^ -o $@
	$(SIZE) $@

$(NAME).hex: $(NAME).elf
	$(OBJCOPY) -O ihex -R .eeprom $< $@

size: $(NAME).elf
	$(SIZE) --mcu=$(MCU) -C $<

flash: $(NAME).hex
	avrdude -p $(MCU) -c arduino -P $(PORT) -b 115200 -U flash:w:$<:i

clean:
	rm -rf build *.elf *.hex
