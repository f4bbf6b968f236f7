/* A minimal controller firmware: reads proteus-edge frames from the UART, keeps the latest pose,
 * tells a silent link from a lost robot, asks for 5 Hz and acts on the acknowledgements.
 *
 * The parser runs where the UART RX interrupt would (uart_rx_isr); complete messages go through
 * a small single-producer/single-consumer ring to the main loop, as on a real board. */
#include <stdio.h>

#include "hal.h"
#include "proteus_fb.h"

#define RING 8                      /* power of two */
#define LINK_TIMEOUT_MS 3000u       /* three missed 1 Hz heartbeats */

static pfb_parser_t parser;
static pfb_msg_t ring[RING];
static volatile uint8_t ring_head, ring_tail;
static uint32_t ring_dropped;

static void uart_rx_isr(uint8_t byte)
{
    pfb_msg_t msg;
    if (pfb_parse_byte(&parser, byte, &msg) == PFB_MSG) {
        if ((uint8_t)(ring_head - ring_tail) < RING) {
            ring[ring_head & (RING - 1)] = msg;
            ring_head++;
        } else {
            ring_dropped++;         /* main loop too slow: keep the older messages */
        }
    }
}

static uint16_t tx_seq;
static uint16_t rate_cmd_seq;
static int rate_acked;

static void send_commands(void)
{
    uint8_t buf[PFB_MAX_FRAME];
    size_t n = pfb_encode_reset_history(tx_seq++, buf, sizeof buf);
    hal_uart_write(buf, n);
    rate_cmd_seq = tx_seq;
    n = pfb_encode_set_rate(tx_seq++, 500, buf, sizeof buf);   /* 5 Hz */
    hal_uart_write(buf, n);
    n = pfb_encode_deck_hint(tx_seq++, 1, buf, sizeof buf);
    hal_uart_write(buf, n);
}

static void handle(const pfb_msg_t *m, uint32_t now, uint32_t *last_heartbeat)
{
    char line[200];
    switch (m->type) {
    case PFB_TYPE_POSE: {
        const pfb_pose_t *p = &m->u.pose;
        static const char *status[] = {"ok", "coarse", "lost"};
        if (p->x_mm == PFB_POS_UNKNOWN) {
            snprintf(line, sizeof line, "pose seq=%u t_us=%llu position=unknown status=%s",
                     m->seq, (unsigned long long)p->t_us, status[p->status]);
        } else {
            snprintf(line, sizeof line,
                     "pose seq=%u t_us=%llu x_mm=%ld y_mm=%ld deck=%u heading_cdeg=%u "
                     "confidence=%u status=%s latency_ms=%u", m->seq,
                     (unsigned long long)p->t_us, (long)p->x_mm, (long)p->y_mm, p->deck,
                     p->heading_cdeg, p->confidence, status[p->status], p->latency_ms);
        }
        break;
    }
    case PFB_TYPE_HEARTBEAT:
        *last_heartbeat = now;
        snprintf(line, sizeof line, "heartbeat seq=%u uptime_s=%lu state=%u sw=%s bundle=%s",
                 m->seq, (unsigned long)m->u.heartbeat.uptime_s, m->u.heartbeat.state,
                 m->u.heartbeat.software_version, m->u.heartbeat.bundle_version);
        break;
    case PFB_TYPE_ACK:
        if (m->u.ack.acked_type == PFB_TYPE_SET_RATE && m->u.ack.acked_seq == rate_cmd_seq) {
            rate_acked = m->u.ack.result == PFB_ACK_OK;
        }
        snprintf(line, sizeof line, "ack seq=%u acked_type=0x%02x acked_seq=%u result=%u",
                 m->seq, m->u.ack.acked_type, m->u.ack.acked_seq, m->u.ack.result);
        break;
    default:    /* commands are for the edge; a controller ignores them */
        snprintf(line, sizeof line, "ignored type=0x%02x seq=%u", m->type, m->seq);
        break;
    }
    hal_log(line);
}

int firmware_run(void)
{
    uint32_t last_heartbeat = 0;
    int silent = 0;
    uint8_t byte;
    char line[256];
    const pfb_counters_t *c = &parser.counters;

    pfb_parser_init(&parser);
    send_commands();
    for (;;) {
        int got = hal_uart_read(&byte);
        uint32_t now = hal_millis();
        if (got < 0) {
            break;
        }
        if (got) {
            uart_rx_isr(byte);
        }
        while (ring_tail != ring_head) {
            handle(&ring[ring_tail & (RING - 1)], now, &last_heartbeat);
            ring_tail++;
        }
        if (!silent && now - last_heartbeat > LINK_TIMEOUT_MS) {
            silent = 1;
            hal_log("link silent: no heartbeat for 3 s");
        } else if (silent && now - last_heartbeat <= LINK_TIMEOUT_MS) {
            silent = 0;
            hal_log("link back");
        }
    }
    snprintf(line, sizeof line,
             "summary frames_ok=%lu crc_errors=%lu framing_errors=%lu unknown_types=%lu "
             "malformed=%lu oversize=%lu seq_gaps=%lu ring_dropped=%lu rate_acked=%d "
             "parser_bytes=%u", (unsigned long)c->frames_ok, (unsigned long)c->crc_errors,
             (unsigned long)c->framing_errors, (unsigned long)c->unknown_types,
             (unsigned long)c->malformed, (unsigned long)c->oversize,
             (unsigned long)c->seq_gaps, (unsigned long)ring_dropped, rate_acked,
             (unsigned)sizeof parser);
    hal_log(line);
    return 0;
}
