/*
 * Compatibility front end (make COMPAT=1): the reference system's single-letter protocol at
 * 57600 baud, for labs wired for it. Our reading of that protocol:
 *
 *   'R'  ready: arm the next activation (the reference host sends it before energising)
 *   'H'  drive the ESU line HIGH: energy on (CUT output; COAG with COMPAT_COAG=1)
 *   'L'  drive it LOW: energy off
 *
 * The reference firmware latched 'H' until 'L'. Here the safety core still applies: every
 * letter R/H/L is a keep-alive, and 200 ms without one turns energy off and disarms; one
 * activation lasts at most 1000 ms from its first 'H' (repeating 'H' while on refreshes the
 * link but never extends the cap); 'H' needs an 'R' first, is refused while the pedal is
 * pressed and inside the off gap. Other bytes (CR/LF included) are ignored and keep nothing
 * alive. Each letter is answered with one line the reference host may ignore:
 *   <letter> <OK|code> o=<0|1> r=<ms left>\n
 */
#include "esu.h"

#include <stdint.h>

#ifndef COMPAT_COAG
#define COMPAT_OUTPUT ESU_CUT
#else
#define COMPAT_OUTPUT ESU_COAG
#endif

static void put_u16(uint16_t v)
{
    char digits[6];
    uint8_t n = sizeof digits - 1u;
    digits[n] = '\0';
    do {
        digits[--n] = (char)('0' + (v % 10u));
        v /= 10u;
    } while (v != 0 && n != 0);
    esu_uart_puts(&digits[n]);
}

static void answer(uint8_t letter, uint8_t code)
{
    struct esu_snapshot s;
    esu_snapshot(&s);
    esu_uart_putc(letter);
    esu_uart_putc(' ');
    esu_uart_puts(esu_code_name(code));
    esu_uart_puts(s.output != ESU_OFF ? " o=1 r=" : " o=0 r=");
    put_u16(s.on_left_ms);
    esu_uart_putc('\n');
}

void proto_init(void)
{
    esu_uart_puts("BOOT compat\n");
}

void proto_byte(uint8_t byte)
{
    uint8_t code;
    struct esu_snapshot s;
    switch (byte) {
    case 'R':
        esu_link_refresh();
        code = esu_request_arm();
        break;
    case 'H':
        esu_link_refresh();
        esu_snapshot(&s);
        code = s.output == COMPAT_OUTPUT ? ESU_OK : esu_request_on(COMPAT_OUTPUT, ESU_MAX_ON_MS);
        break;
    case 'L':
        esu_link_refresh();
        esu_request_off();
        code = ESU_OK;
        break;
    default:
        return;
    }
    if (code == ESU_OK)
        esu_count_ok();
    else
        esu_note(code, 0);
    answer(byte, code);
}

void proto_poll(void)
{
}
