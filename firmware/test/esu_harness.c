/*
 * esu-harness: runs the ESU firmware in simavr, paced to the wall clock, with UART0 on a pty.
 *
 *   esu-harness [--no-pace] [--mcu atmega328p] [--freq 16000000] firmware.elf
 *
 * stdout, one line per event, flushed per line; the first line is always the pty:
 *   PTY /dev/pts/N
 *   PIN t_us=<sim time> cut=<0|1> coag=<0|1> pedal=<0|1>   every change (pedal=1: pressed)
 *   RX t_us=<sim time> <line>     a line the host sent, when its '\n' entered the UART
 *   TX t_us=<sim time> <line>     a line the firmware sent, when its '\n' left the UART
 *   EXIT t_us=<sim time> state=<n> the simulated CPU stopped (crash or sleep with cli)
 * Non-printable bytes in RX/TX lines are written as \xNN.
 *
 * stdin, one command per line (the control channel):
 *   pedal 1 | pedal 0     press / release the surgeon's pedal (PD2 driven low / high)
 *   quit                  exit (so does end of file on stdin)
 *
 * An output counts as on only when its pin is an output driven high (DDR and PORT bits set):
 * at reset the pins are inputs and the board's pull-downs hold the MOSFET gates low.
 * Simulated time is cycles / frequency. The run loop sleeps whenever the simulation is ahead of
 * the wall clock, so host-side timeouts and the firmware's timers agree to about a millisecond.
 * simavr's own log goes to stderr.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <pty.h>
#include <signal.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <avr_ioport.h>
#include <avr_uart.h>
#include <sim_avr.h>
#include <sim_elf.h>

/* ATmega328P data-space addresses. */
#define ADDR_DDRB 0x24
#define ADDR_PORTB 0x25
#define ADDR_PIND 0x29
#define ADDR_UCSR0B 0xC1
#define RXEN0_BIT 0x10
#define PEDAL_PIN 2
#define CUT_BIT 0x01
#define COAG_BIT 0x02

#define BUF_SIZE 65536
#define LINE_MAX_LOG 256

static avr_t *avr;
static int pty_master = -1;
static int uart_xon = 1;
static uint8_t in_buf[BUF_SIZE];
static size_t in_len;
static uint8_t out_buf[BUF_SIZE];
static size_t out_len;
static int out_dropped;
static char rx_line[LINE_MAX_LOG * 4 + 1], tx_line[LINE_MAX_LOG * 4 + 1];
static size_t rx_line_len, tx_line_len;
static int pedal_pressed;
static avr_irq_t *pedal_irq;
static int last_cut = -1, last_coag = -1, last_pedal = -1;

static unsigned long long sim_us(void)
{
    return (unsigned long long)(avr->cycle * 1000000ULL / avr->frequency);
}

static void log_to_stderr(avr_t *a, const int level, const char *format, va_list ap)
{
    (void)a;
    if (level <= LOG_WARNING) {
        fputs("simavr: ", stderr);
        vfprintf(stderr, format, ap);
    }
}

static void line_append(char *line, size_t *len, uint8_t byte)
{
    if (*len >= LINE_MAX_LOG * 4 - 4)
        return;
    if (byte >= 0x20 && byte < 0x7f && byte != '\\')
        line[(*len)++] = (char)byte;
    else
        *len += (size_t)snprintf(line + *len, 5, "\\x%02X", byte);
    line[*len] = '\0';
}

static void line_flush(const char *tag, char *line, size_t *len)
{
    printf("%s t_us=%llu %s\n", tag, sim_us(), line);
    *len = 0;
    line[0] = '\0';
}

static void uart_output(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    uint8_t byte = (uint8_t)value;
    if (out_len < BUF_SIZE) {
        out_buf[out_len++] = byte;
    } else if (!out_dropped) {
        out_dropped = 1;
        fprintf(stderr, "esu-harness: nobody reads the pty; dropping firmware output\n");
    }
    if (byte == '\n')
        line_flush("TX", tx_line, &tx_line_len);
    else
        line_append(tx_line, &tx_line_len, byte);
}

static void uart_xon_cb(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)value;
    (void)param;
    uart_xon = 1;
}

static void uart_xoff_cb(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)value;
    (void)param;
    uart_xon = 0;
}

static void report_pins(void)
{
    uint8_t driven = avr->data[ADDR_DDRB] & avr->data[ADDR_PORTB];
    int cut = (driven & CUT_BIT) != 0, coag = (driven & COAG_BIT) != 0;
    if (cut != last_cut || coag != last_coag || pedal_pressed != last_pedal) {
        last_cut = cut;
        last_coag = coag;
        last_pedal = pedal_pressed;
        printf("PIN t_us=%llu cut=%d coag=%d pedal=%d\n", sim_us(), cut, coag, pedal_pressed);
    }
}

/* The pedal is an external switch: it keeps driving PD2 whatever the MCU does (resets too). */
static void drive_pedal(void)
{
    uint8_t level = pedal_pressed ? 0 : 1;
    if (((avr->data[ADDR_PIND] >> PEDAL_PIN) & 1) != level) {
        avr_raise_irq(pedal_irq, level);
        if (level)
            avr->data[ADDR_PIND] |= (uint8_t)(1u << PEDAL_PIN);
        else
            avr->data[ADDR_PIND] &= (uint8_t)~(1u << PEDAL_PIN);
    }
}

static void feed_uart(avr_irq_t *uart_in)
{
    size_t sent = 0;
    if (!(avr->data[ADDR_UCSR0B] & RXEN0_BIT))
        return; /* receiver off (reset, start-up): a real UART would lose these bytes too */
    while (uart_xon && sent < in_len) {
        uint8_t byte = in_buf[sent++];
        avr_raise_irq(uart_in, byte);
        if (byte == '\n')
            line_flush("RX", rx_line, &rx_line_len);
        else
            line_append(rx_line, &rx_line_len, byte);
    }
    if (sent) {
        memmove(in_buf, in_buf + sent, in_len - sent);
        in_len -= sent;
    }
}

static int handle_control(void)
{
    static char cmd[128];
    static size_t cmd_len;
    char chunk[128];
    ssize_t n = read(STDIN_FILENO, chunk, sizeof chunk);
    if (n <= 0)
        return 0;
    for (ssize_t i = 0; i < n; i++) {
        if (chunk[i] != '\n') {
            if (cmd_len < sizeof cmd - 1)
                cmd[cmd_len++] = chunk[i];
            continue;
        }
        cmd[cmd_len] = '\0';
        cmd_len = 0;
        if (strcmp(cmd, "pedal 1") == 0) {
            pedal_pressed = 1;
        } else if (strcmp(cmd, "pedal 0") == 0) {
            pedal_pressed = 0;
        } else if (strcmp(cmd, "quit") == 0) {
            return 0;
        } else {
            fprintf(stderr, "esu-harness: unknown control command '%s'\n", cmd);
        }
        drive_pedal();
        report_pins();
    }
    return 1;
}

static double wall_us(const struct timespec *start)
{
    struct timespec now;
    clock_gettime(CLOCK_MONOTONIC, &now);
    return (double)(now.tv_sec - start->tv_sec) * 1e6 + (double)(now.tv_nsec - start->tv_nsec) / 1e3;
}

static int open_pty(char *name)
{
    int master, slave;
    struct termios tio;
    if (openpty(&master, &slave, name, NULL, NULL) < 0) {
        perror("esu-harness: openpty");
        exit(2);
    }
    /* Raw from the start: no echo, no CR/LF translation, before any client opens the slave.
     * The slave stays open here so the master never reads EIO between clients. */
    tcgetattr(slave, &tio);
    cfmakeraw(&tio);
    tcsetattr(slave, TCSANOW, &tio);
    fcntl(master, F_SETFL, fcntl(master, F_GETFL) | O_NONBLOCK);
    return master;
}

int main(int argc, char **argv)
{
    const char *mcu = "atmega328p";
    unsigned long freq = 16000000UL;
    const char *path = NULL;
    int pace = 1;
    for (int i = 1; i < argc; i++) {
        if (strcmp(argv[i], "--no-pace") == 0)
            pace = 0;
        else if (strcmp(argv[i], "--mcu") == 0 && i + 1 < argc)
            mcu = argv[++i];
        else if (strcmp(argv[i], "--freq") == 0 && i + 1 < argc)
            freq = strtoul(argv[++i], NULL, 10);
        else
            path = argv[i];
    }
    if (path == NULL) {
        fprintf(stderr, "usage: %s [--no-pace] [--mcu NAME] [--freq HZ] firmware.elf\n", argv[0]);
        return 2;
    }
    setvbuf(stdout, NULL, _IOLBF, 0);
    signal(SIGPIPE, SIG_IGN);
    avr_global_logger_set(log_to_stderr);

    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(path, &fw) != 0) {
        fprintf(stderr, "esu-harness: cannot read %s\n", path);
        return 2;
    }
    avr = avr_make_mcu_by_name(fw.mmcu[0] ? fw.mmcu : mcu);
    if (avr == NULL) {
        fprintf(stderr, "esu-harness: unknown mcu %s\n", mcu);
        return 2;
    }
    avr_init(avr);
    avr->log = LOG_WARNING;
    avr_load_firmware(avr, &fw);
    if (avr->frequency == 0 || fw.frequency == 0)
        avr->frequency = (uint32_t)freq;

    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    avr_irq_t *uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                            uart_output, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON),
                            uart_xon_cb, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF),
                            uart_xoff_cb, NULL);
    pedal_irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), PEDAL_PIN);

    char name[256];
    pty_master = open_pty(name);
    printf("PTY %s\n", name);
    drive_pedal();
    report_pins();

    struct timespec start;
    clock_gettime(CLOCK_MONOTONIC, &start);
    int stdin_open = 1;
    double lag_warned_at = 0;
    for (;;) {
        for (int i = 0; i < 256; i++) {
            int state = avr_run(avr);
            if (state == cpu_Done || state == cpu_Crashed) {
                report_pins();
                printf("EXIT t_us=%llu state=%d\n", sim_us(), state);
                return 1;
            }
            report_pins();
        }
        drive_pedal();
        feed_uart(uart_in);

        double ahead_us = pace ? (double)sim_us() - wall_us(&start) : 0.0;
        if (pace && ahead_us < -50000.0 && wall_us(&start) - lag_warned_at > 1e6) {
            lag_warned_at = wall_us(&start);
            fprintf(stderr, "esu-harness: simulation %.0f ms behind the wall clock\n",
                    -ahead_us / 1000.0);
        }
        struct pollfd fds[2] = {
            {.fd = pty_master, .events = (short)((in_len < BUF_SIZE / 2 ? POLLIN : 0) |
                                                 (out_len ? POLLOUT : 0))},
            {.fd = stdin_open ? STDIN_FILENO : -1, .events = POLLIN},
        };
        struct timespec wait = {0, 0};
        if (ahead_us > 200.0) {
            wait.tv_sec = (time_t)(ahead_us / 1e6);
            wait.tv_nsec = (long)((ahead_us - (double)wait.tv_sec * 1e6) * 1e3);
        }
        if (ppoll(fds, 2, &wait, NULL) < 0 && errno != EINTR) {
            perror("esu-harness: poll");
            return 2;
        }
        if (fds[0].revents & POLLIN) {
            ssize_t n = read(pty_master, in_buf + in_len, BUF_SIZE / 2);
            if (n > 0)
                in_len += (size_t)n;
        }
        if (out_len && (fds[0].revents & POLLOUT)) {
            ssize_t n = write(pty_master, out_buf, out_len);
            if (n > 0) {
                memmove(out_buf, out_buf + n, out_len - (size_t)n);
                out_len -= (size_t)n;
                out_dropped = 0;
            }
        }
        if (fds[1].revents & (POLLIN | POLLHUP)) {
            if (!handle_control())
                return 0;
        }
    }
}
