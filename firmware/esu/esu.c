/*
 * Safety core of the ESU switch: outputs, the 1 kHz safety tick, UART driver, hardware WDT.
 *
 * Every safeguard that must hold "whatever the host does" lives in the Timer0 interrupt, not
 * in the main loop: a host that stops talking, a main loop stuck parsing, or a protocol bug
 * cannot keep an output on past the link timeout or the on-time cap. If the tick itself dies,
 * the main loop stops kicking the hardware watchdog and the MCU resets; at reset every pin is
 * an input, and the board's pull-downs hold the MOSFET gates low.
 */
#include "esu.h"

#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/wdt.h>
#include <util/atomic.h>

#ifndef ESU_BAUD
#define ESU_BAUD 115200UL
#endif

#define OUT_MASK (_BV(PB0) | _BV(PB1))
#define LED_BIT _BV(PB5)
#define PEDAL_BIT _BV(PD2)
#define RX_SIZE 128u /* power of two */

/* Kept across the C runtime start-up; read by the .init3 hook before anything else runs. */
uint8_t esu_mcusr __attribute__((section(".noinit")));

static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint8_t rx_head, rx_tail, rx_overrun;
static volatile uint16_t rx_idle;

static volatile uint8_t armed, output, last_code;
static volatile uint16_t link_left, on_left, gap_left;
static volatile uint16_t frames_ok, frames_bad, wdt_trips;
static volatile uint32_t uptime;

static const char *const code_names[ESU_CODE_COUNT] = {
    "OK", "ECRC", "EFRAME", "ESEQ", "ECMD", "EARG", "EPEDAL", "ENARM", "EGAP", "EBUSY",
    "EOVR", "WDT", "CAP",
};

const char *esu_code_name(uint8_t code)
{
    return code < ESU_CODE_COUNT ? code_names[code] : "?";
}

/*
 * Runs before the C runtime clears memory: outputs driven low at once, and the watchdog,
 * which stays enabled (at its shortest period) after a watchdog reset, is stopped before the
 * start-up code could be reset by it in a loop.
 */
void esu_early_init(void) __attribute__((naked, used, section(".init3")));
void esu_early_init(void)
{
    PORTB &= (uint8_t)~(OUT_MASK | LED_BIT);
    DDRB |= OUT_MASK | LED_BIT;
    esu_mcusr = MCUSR;
    MCUSR = 0;
    wdt_disable();
}

/* Interrupt context or interrupts off. */
static void outputs_off(uint8_t cause)
{
    PORTB &= (uint8_t)~(OUT_MASK | LED_BIT);
    if (output != ESU_OFF) {
        gap_left = ESU_MIN_GAP_MS;
        if (cause != ESU_OK)
            last_code = cause;
    }
    output = ESU_OFF;
    on_left = 0;
    armed = 0;
}

ISR(TIMER0_COMPA_vect)
{
    uptime++;
    if (rx_idle != UINT16_MAX)
        rx_idle++;
    if (link_left != 0 && --link_left == 0) {
        outputs_off(ESU_EV_WDT);
        last_code = ESU_EV_WDT;
        wdt_trips++;
    }
    if (output != ESU_OFF) {
        if (on_left <= 1)
            outputs_off(ESU_EV_CAP);
        else
            on_left--;
        if (!(PIND & PEDAL_BIT))
            outputs_off(ESU_E_PEDAL);
    } else if (gap_left != 0) {
        gap_left--;
    }
}

ISR(USART_RX_vect)
{
    uint8_t status = UCSR0A;
    uint8_t byte = UDR0;
    uint8_t next = (uint8_t)((rx_head + 1u) & (RX_SIZE - 1u));
    if ((status & (_BV(FE0) | _BV(DOR0))) || next == rx_tail) {
        rx_overrun = 1;
    } else {
        rx_buf[rx_head] = byte;
        rx_head = next;
    }
    rx_idle = 0;
}

void esu_init(void)
{
    /* Outputs were driven low in .init3; the pedal sense is an input with pull-up. */
    DDRD &= (uint8_t)~PEDAL_BIT;
    PORTD |= PEDAL_BIT;

    uint16_t ubrr = (uint16_t)((F_CPU + ESU_BAUD * 4UL) / (ESU_BAUD * 8UL) - 1UL);
    UBRR0H = (uint8_t)(ubrr >> 8);
    UBRR0L = (uint8_t)ubrr;
    UCSR0A = _BV(U2X0);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00); /* 8N1 */
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);

    TCCR0A = _BV(WGM01);             /* CTC */
    OCR0A = (uint8_t)(F_CPU / 64UL / 1000UL - 1UL);
    TCCR0B = _BV(CS01) | _BV(CS00);  /* clk/64: 1 kHz compare match */
    TIMSK0 = _BV(OCIE0A);

    rx_idle = UINT16_MAX;
    wdt_enable(WDTO_60MS);
    sei();
}

void esu_poll(void)
{
    static uint32_t kicked_at;
    uint32_t now;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { now = uptime; }
    /* Only a living tick may keep the MCU alive: the tick is what enforces the safeguards. */
    if (now != kicked_at) {
        kicked_at = now;
        wdt_reset();
    }
}

void esu_idle(void)
{
    cli();
    if (rx_head == rx_tail) {
        sleep_enable();
        sei();
        sleep_cpu(); /* the instruction after sei runs first, so no wake-up is lost */
        sleep_disable();
    } else {
        sei();
    }
}

int16_t esu_uart_getc(void)
{
    int16_t byte = -1;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        if (rx_overrun) {
            rx_overrun = 0;
            byte = 0x100; /* an overrun is delivered in-band so the parser drops the frame */
        } else if (rx_head != rx_tail) {
            byte = rx_buf[rx_tail];
            rx_tail = (uint8_t)((rx_tail + 1u) & (RX_SIZE - 1u));
        }
    }
    return byte;
}

void esu_uart_putc(uint8_t byte)
{
    while (!(UCSR0A & _BV(UDRE0)))
        esu_poll();
    UDR0 = byte;
}

void esu_uart_puts(const char *text)
{
    while (*text)
        esu_uart_putc((uint8_t)*text++);
}

uint8_t esu_pedal_pressed(void)
{
    return !(PIND & PEDAL_BIT);
}

uint16_t esu_rx_idle_ms(void)
{
    uint16_t idle;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { idle = rx_idle; }
    return idle;
}

void esu_link_refresh(void)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { link_left = ESU_LINK_TIMEOUT_MS; }
}

uint8_t esu_request_arm(void)
{
    uint8_t code = ESU_OK;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        if (esu_pedal_pressed())
            code = ESU_E_PEDAL;
        else if (link_left == 0)
            code = ESU_E_NARM; /* unreachable after a valid frame; kept as a guard */
        else
            armed = 1;
    }
    return code;
}

uint8_t esu_request_on(uint8_t out, uint16_t ms)
{
    uint8_t code = ESU_OK;
    if ((out != ESU_CUT && out != ESU_COAG) || ms == 0 || ms > ESU_MAX_ON_MS)
        return ESU_E_ARG;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        if (esu_pedal_pressed())
            code = ESU_E_PEDAL;
        else if (output != ESU_OFF)
            code = ESU_E_BUSY;
        else if (!armed || link_left == 0)
            code = ESU_E_NARM;
        else if (gap_left != 0)
            code = ESU_E_GAP;
        if (code == ESU_OK) {
            armed = 0; /* one ARM, one activation */
            output = out;
            on_left = ms;
            PORTB |= (uint8_t)((out == ESU_CUT ? _BV(PB0) : _BV(PB1)) | LED_BIT);
        }
    }
    return code;
}

void esu_request_off(void)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { outputs_off(ESU_OK); }
}

void esu_note(uint8_t code, uint8_t bad_frame)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        last_code = code;
        if (bad_frame)
            frames_bad++;
    }
}

void esu_count_ok(void)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { frames_ok++; }
}

void esu_snapshot(struct esu_snapshot *s)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        s->armed = armed;
        s->output = output;
        s->on_left_ms = on_left;
        s->gap_left_ms = gap_left;
        s->pedal_level = (PIND & PEDAL_BIT) ? 1 : 0;
        s->last_code = last_code;
        s->frames_ok = frames_ok;
        s->frames_bad = frames_bad;
        s->wdt_trips = wdt_trips;
        s->uptime_ms = uptime;
        s->reset_flags = esu_mcusr;
    }
}

int main(void)
{
    esu_init();
    proto_init();
    for (;;) {
        int16_t byte;
        esu_poll();
        while ((byte = esu_uart_getc()) >= 0) {
            proto_byte((uint8_t)(byte > 0xff ? 0 : byte));
            if (byte > 0xff)
                esu_note(ESU_E_OVR, 0);
            esu_poll();
        }
        proto_poll();
        esu_idle();
    }
}
