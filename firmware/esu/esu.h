/*
 * ESU switch firmware for the Arduino UNO (ATmega328P, 16 MHz): the safety core.
 *
 * The core owns the output pins, the 1 kHz safety tick and every safeguard that does not
 * depend on the host: the link watchdog, the on-time cap, the minimum off gap, the pedal
 * interlock and the hardware watchdog kick. A protocol front end (proto.c, or compat.c with
 * COMPAT=1) turns host bytes into the requests below and formats the replies; it cannot switch
 * an output except through esu_request_on(), which re-checks every safeguard.
 *
 * Pins (Arduino names):
 *   D8  / PB0  CUT output  (gate of the CUT MOSFET, 10 k pull-down on the board)
 *   D9  / PB1  COAG output (gate of the COAG MOSFET, 10 k pull-down on the board)
 *   D13 / PB5  LED, lit while either output is on (mirrors the outputs; no safety meaning)
 *   D2  / PD2  pedal sense input, internal pull-up, LOW = the surgeon's pedal is pressed
 */
#ifndef ESU_H
#define ESU_H

#include <stdint.h>

#define ESU_LINK_TIMEOUT_MS 200u /* no valid frame for this long: energy off, ARM cleared */
#define ESU_MAX_ON_MS 1000u      /* hard cap of one activation (the ON argument's maximum) */
#define ESU_MIN_GAP_MS 200u      /* shortest time between an off edge and the next ON */
#define ESU_FRAME_IDLE_MS 20u    /* a partial frame silent this long is refused */

enum esu_output { ESU_OFF = 0, ESU_CUT = 1, ESU_COAG = 2 };

/* Result codes: the verdict of a request and the "last error/event" the replies report. */
enum esu_code {
    ESU_OK = 0,
    ESU_E_CRC,    /* checksum mismatch */
    ESU_E_FRAME,  /* garbage, truncated, overlong or malformed frame */
    ESU_E_SEQ,    /* sequence number not above the last accepted one (replay, reorder) */
    ESU_E_CMD,    /* unknown command */
    ESU_E_ARG,    /* missing, extra or out-of-range argument */
    ESU_E_PEDAL,  /* ON/ARM refused, or output cut, because the pedal is pressed */
    ESU_E_NARM,   /* ON without a preceding ARM */
    ESU_E_GAP,    /* ON inside the minimum off gap */
    ESU_E_BUSY,   /* ON while an output is already on */
    ESU_E_OVR,    /* receive buffer overrun: bytes were lost */
    ESU_EV_WDT,   /* the link watchdog expired */
    ESU_EV_CAP,   /* the on-time cap ended an activation */
    ESU_CODE_COUNT
};

/* A consistent copy of the core state, taken with interrupts off. */
struct esu_snapshot {
    uint8_t armed;
    uint8_t output;       /* enum esu_output */
    uint16_t on_left_ms;  /* remaining on-time of the activation, 0 while off */
    uint16_t gap_left_ms; /* remaining off gap, 0 when an ON could start */
    uint8_t pedal_level;  /* raw level of PD2: 0 = pressed */
    uint8_t last_code;    /* enum esu_code */
    uint16_t frames_ok;
    uint16_t frames_bad;
    uint16_t wdt_trips;
    uint32_t uptime_ms;
    uint8_t reset_flags;  /* MCUSR at boot: 1 power-on, 2 external, 4 brown-out, 8 watchdog */
};

const char *esu_code_name(uint8_t code);

/* Core API, main-loop context. */
void esu_init(void);
void esu_poll(void);                 /* kick the hardware WDT if the tick is alive */
void esu_idle(void);                 /* sleep until the next interrupt unless bytes wait */
int16_t esu_uart_getc(void);         /* next received byte or -1 */
void esu_uart_putc(uint8_t byte);
void esu_uart_puts(const char *text);
uint8_t esu_pedal_pressed(void);
void esu_link_refresh(void);         /* a valid frame arrived */
uint8_t esu_request_arm(void);       /* returns enum esu_code */
uint8_t esu_request_on(uint8_t output, uint16_t ms);
void esu_request_off(void);
void esu_note(uint8_t code, uint8_t bad_frame); /* record a refusal in the counters */
void esu_count_ok(void);
void esu_snapshot(struct esu_snapshot *out);
uint16_t esu_rx_idle_ms(void);       /* ms since the last received byte (saturating) */

/* The protocol front end, implemented by proto.c or compat.c. */
void proto_init(void);
void proto_byte(uint8_t byte);
void proto_poll(void); /* called every main-loop pass: frame timeouts */

#endif
