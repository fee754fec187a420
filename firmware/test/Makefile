# Emulator harness: the ESU firmware in simavr, UART0 on a pty, paced to the wall clock.
#   make            builds esu-harness (needs Debian's libsimavr-dev, libelf-dev)
#   make run        runs it on ../esu/esu.elf
CC      ?= cc
SIMAVR_CFLAGS ?= $(shell pkg-config --cflags simavr 2>/dev/null || echo -I/usr/include/simavr)
CFLAGS  ?= -O2 -g
CFLAGS  += -std=gnu11 -Wall -Wextra -Werror $(SIMAVR_CFLAGS)
LDLIBS  := -lsimavr -lelf -lutil -lpthread

.PHONY: all run clean
all: esu-harness

esu-harness: esu_harness.c Makefile
	$(CC) $(CFLAGS) $< -o $@ $(LDLIBS)

run: esu-harness
	$(MAKE) -C ../esu
	./esu-harness ../esu/esu.elf

clean:
	rm -f esu-harness
