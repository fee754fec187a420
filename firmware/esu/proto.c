/*
 * Framed text protocol (the default build). See firmware/README.md for the full grammar.
 *
 *   request  $<seq>,<CMD>[,<arg>]*<XX>\n
 *   reply    $<seq>,<VERDICT>,a=..,o=..,r=..,g=..,p=..,e=..,n=..,b=..,w=..,l=..,t=..,x=..*<XX>\n
 *
 * XX is the CRC-8 (polynomial 0x07, init 0x00, no reflection, no final XOR; "CRC-8/SMBUS",
 * check value 0xF4 for "123456789") of the bytes between '$' and '*', as two upper-case hex
 * digits. A frame is refused, and changes nothing but the error counters, when it is garbage,
 * truncated, overlong, fails its checksum, or carries a sequence number not strictly above the
 * last accepted one. A frame that passes those checks consumes its sequence number and
 * refreshes the link watchdog, whether or not its command is then granted.
 */
#include "esu.h"

#include <avr/interrupt.h>
#include <stdint.h>
#include <string.h>

#define FRAME_MAX 48u /* payload bytes between '$' and '\n' */

static char frame[FRAME_MAX + 1u];
static uint8_t frame_len;
static uint8_t in_frame, frame_broken, garbage;
static uint32_t last_seq;

static uint8_t crc8_update(uint8_t crc, uint8_t byte)
{
    crc ^= byte;
    for (uint8_t i = 0; i < 8; i++)
        crc = (uint8_t)((crc & 0x80u) ? (uint8_t)(crc << 1) ^ 0x07u : (uint8_t)(crc << 1));
    return crc;
}

static uint8_t crc8(const char *text, uint8_t len)
{
    uint8_t crc = 0;
    while (len--)
        crc = crc8_update(crc, (uint8_t)*text++);
    return crc;
}

static int8_t hex_value(char c)
{
    if (c >= '0' && c <= '9')
        return (int8_t)(c - '0');
    if (c >= 'A' && c <= 'F')
        return (int8_t)(c - 'A' + 10);
    return -1;
}

/* Decimal without sign, leading zeros or overflow; returns 0 on success. */
static uint8_t parse_u32(const char *text, uint8_t len, uint32_t *value)
{
    uint32_t v = 0;
    if (len == 0 || len > 10 || (len > 1 && text[0] == '0'))
        return 1;
    for (uint8_t i = 0; i < len; i++) {
        if (text[i] < '0' || text[i] > '9')
            return 1;
        uint32_t digit = (uint32_t)(text[i] - '0');
        if (v > (UINT32_MAX - digit) / 10u)
            return 1;
        v = v * 10u + digit;
    }
    *value = v;
    return 0;
}

/* Output helpers: a reply is built and checksummed as it is sent. */
static uint8_t tx_crc;

static void tx_text(const char *text)
{
    while (*text) {
        tx_crc = crc8_update(tx_crc, (uint8_t)*text);
        esu_uart_putc((uint8_t)*text++);
    }
}

static void tx_u32(uint32_t v)
{
    char digits[11];
    uint8_t n = sizeof digits - 1u;
    digits[n] = '\0';
    do {
        digits[--n] = (char)('0' + (v % 10u));
        v /= 10u;
    } while (v != 0 && n != 0);
    tx_text(&digits[n]);
}

static void tx_field(const char *key, uint32_t v)
{
    tx_text(key);
    tx_u32(v);
}

static void reply(uint32_t seq, uint8_t verdict)
{
    static const char hex[] = "0123456789ABCDEF";
    static const char *const outputs[] = {"off", "cut", "coag"};
    struct esu_snapshot s;
    esu_snapshot(&s);
    tx_crc = 0;
    esu_uart_putc('$');
    tx_u32(seq);
    tx_text(",");
    tx_text(verdict == 0xffu ? "BOOT" : esu_code_name(verdict));
    tx_field(",a=", s.armed);
    tx_text(",o=");
    tx_text(outputs[s.output < 3u ? s.output : 0u]);
    tx_field(",r=", s.on_left_ms);
    tx_field(",g=", s.gap_left_ms);
    tx_field(",p=", s.pedal_level);
    tx_text(",e=");
    tx_text(esu_code_name(s.last_code));
    tx_field(",n=", s.frames_ok);
    tx_field(",b=", s.frames_bad);
    tx_field(",w=", s.wdt_trips);
    tx_field(",l=", last_seq);
    tx_field(",t=", s.uptime_ms);
    tx_field(",x=", s.reset_flags);
    esu_uart_putc('*');
    esu_uart_putc((uint8_t)hex[tx_crc >> 4]);
    esu_uart_putc((uint8_t)hex[tx_crc & 0x0fu]);
    esu_uart_putc('\n');
}

static void refuse(uint32_t seq, uint8_t code)
{
    esu_note(code, 1);
    reply(seq, code);
}

static uint8_t token_is(const char *tok, uint8_t len, const char *word)
{
    return strlen(word) == len && memcmp(tok, word, len) == 0;
}

/* Splits frame[start..end) at commas into at most 4 fields; returns the count, 0xff if more. */
static uint8_t split(uint8_t start, uint8_t end, uint8_t *pos, uint8_t *len)
{
    uint8_t n = 0;
    uint8_t field_start = start;
    for (uint8_t i = start; i <= end; i++) {
        if (i == end || frame[i] == ',') {
            if (n == 4u)
                return 0xffu;
            pos[n] = field_start;
            len[n] = (uint8_t)(i - field_start);
            n++;
            field_start = (uint8_t)(i + 1u);
        }
    }
    return n;
}

static void handle_frame(void)
{
    uint8_t pos[4], len[4];
    uint32_t seq, ms;
    const char *star = memchr(frame, '*', frame_len);
    if (star == NULL || (uint8_t)(star - frame) + 3u != frame_len) {
        refuse(0, ESU_E_FRAME);
        return;
    }
    uint8_t body = (uint8_t)(star - frame);
    int8_t hi = hex_value(star[1]), lo = hex_value(star[2]);
    if (hi < 0 || lo < 0) {
        refuse(0, ESU_E_FRAME);
        return;
    }
    if (crc8(frame, body) != (uint8_t)((hi << 4) | lo)) {
        refuse(0, ESU_E_CRC); /* the seq of a corrupt frame cannot be trusted: reply 0 */
        return;
    }
    uint8_t n = split(0, body, pos, len);
    if (n == 0xffu || n < 2u || parse_u32(&frame[pos[0]], len[0], &seq) || seq == 0) {
        refuse(0, ESU_E_FRAME);
        return;
    }
    if (seq <= last_seq) {
        refuse(seq, ESU_E_SEQ);
        return;
    }
    /* Checksum and sequence hold: the host is alive and this frame is its latest word. */
    last_seq = seq;
    esu_link_refresh();

    const char *cmd = &frame[pos[1]];
    uint8_t cmd_len = len[1];
    uint8_t verdict = ESU_OK;
    if (token_is(cmd, cmd_len, "PING") || token_is(cmd, cmd_len, "STATUS")) {
        verdict = n == 2u ? ESU_OK : ESU_E_ARG;
    } else if (token_is(cmd, cmd_len, "ARM")) {
        verdict = n == 2u ? esu_request_arm() : ESU_E_ARG;
    } else if (token_is(cmd, cmd_len, "OFF")) {
        esu_request_off(); /* whatever its arguments: an OFF is never refused */
        verdict = n == 2u ? ESU_OK : ESU_E_ARG;
    } else if (token_is(cmd, cmd_len, "ON")) {
        uint8_t out = 0;
        if (n == 4u && token_is(&frame[pos[2]], len[2], "cut"))
            out = ESU_CUT;
        else if (n == 4u && token_is(&frame[pos[2]], len[2], "coag"))
            out = ESU_COAG;
        if (out == 0 || parse_u32(&frame[pos[3]], len[3], &ms) || ms > ESU_MAX_ON_MS)
            verdict = ESU_E_ARG;
        else
            verdict = esu_request_on(out, (uint16_t)ms);
#ifdef ESU_TEST_HOOKS
    } else if (token_is(cmd, cmd_len, "HANG")) {
        /* Test builds only: a firmware hang, to prove the hardware watchdog reset. */
        cli();
        for (;;) {
        }
#endif
    } else {
        verdict = ESU_E_CMD;
    }
    if (verdict == ESU_OK) {
        esu_count_ok();
        reply(seq, ESU_OK);
    } else {
        refuse(seq, verdict);
    }
}

static void drop_frame(void)
{
    in_frame = 0;
    frame_len = 0;
    frame_broken = 0;
}

void proto_init(void)
{
    drop_frame();
    garbage = 0;
    last_seq = 0;
    reply(0, 0xffu); /* "$0,BOOT,...": tells the host the MCU (re)started */
}

void proto_byte(uint8_t byte)
{
    if (byte == '$') {
        if (in_frame || garbage)
            refuse(0, ESU_E_FRAME); /* a truncated frame, or garbage before this one */
        drop_frame();
        garbage = 0;
        in_frame = 1;
        return;
    }
    if (byte == '\n') {
        if (in_frame) {
            if (frame_broken)
                refuse(0, ESU_E_FRAME);
            else
                handle_frame();
        } else if (garbage) {
            refuse(0, ESU_E_FRAME);
        }
        drop_frame();
        garbage = 0;
        return;
    }
    if (!in_frame) {
        garbage = 1;
        return;
    }
    if (byte < 0x20u || byte > 0x7eu || frame_len >= FRAME_MAX)
        frame_broken = 1;
    else
        frame[frame_len++] = (char)byte;
}

void proto_poll(void)
{
    /* A partial frame (or garbage) followed by silence is refused rather than kept forever. */
    if ((in_frame || garbage) && esu_rx_idle_ms() >= ESU_FRAME_IDLE_MS) {
        refuse(0, ESU_E_FRAME);
        drop_frame();
        garbage = 0;
    }
}
