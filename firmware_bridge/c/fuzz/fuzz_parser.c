/* libFuzzer target for the byte-at-a-time parser.
 *
 * First input byte, bit 0 = 0: the rest is a raw byte stream fed to the parser.
 *                   bit 0 = 1: the rest is header + payload; the harness appends a valid CRC
 *                   and COBS-encodes it, so mutations reach the payload checks behind the CRC.
 * Invariants checked (abort on violation): every accepted message re-encodes to a frame that
 * decodes to the same message; counters add up; the parser never reads or writes out of
 * bounds (ASan) and has no undefined behaviour (UBSan). */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "proteus_fb.h"

static int same(const pfb_msg_t *a, const pfb_msg_t *b)
{
    if (a->type != b->type || a->seq != b->seq) {
        return 0;
    }
    switch (a->type) {
    case PFB_TYPE_POSE:
        return a->u.pose.t_us == b->u.pose.t_us && a->u.pose.x_mm == b->u.pose.x_mm &&
               a->u.pose.y_mm == b->u.pose.y_mm && a->u.pose.deck == b->u.pose.deck &&
               a->u.pose.heading_cdeg == b->u.pose.heading_cdeg &&
               a->u.pose.confidence == b->u.pose.confidence &&
               a->u.pose.status == b->u.pose.status &&
               a->u.pose.latency_ms == b->u.pose.latency_ms;
    case PFB_TYPE_HEARTBEAT:
        return a->u.heartbeat.uptime_s == b->u.heartbeat.uptime_s &&
               a->u.heartbeat.state == b->u.heartbeat.state &&
               strcmp(a->u.heartbeat.software_version, b->u.heartbeat.software_version) == 0 &&
               strcmp(a->u.heartbeat.bundle_version, b->u.heartbeat.bundle_version) == 0;
    case PFB_TYPE_ACK:
        return a->u.ack.acked_type == b->u.ack.acked_type &&
               a->u.ack.acked_seq == b->u.ack.acked_seq && a->u.ack.result == b->u.ack.result;
    case PFB_TYPE_DECK_HINT: return a->u.deck_hint == b->u.deck_hint;
    case PFB_TYPE_SET_RATE: return a->u.rate_chz == b->u.rate_chz;
    default: return 1;
    }
}

static void check_roundtrip(const pfb_msg_t *m)
{
    uint8_t buf[PFB_MAX_FRAME];
    pfb_parser_t p;
    pfb_msg_t again;
    size_t n = pfb_encode(m, buf, sizeof buf), i;
    int got = 0;
    if (n == 0) {
        abort();                    /* an accepted message must be encodable */
    }
    pfb_parser_init(&p);
    for (i = 0; i < n; i++) {
        if (pfb_parse_byte(&p, buf[i], &again) == PFB_MSG) {
            got++;
        }
    }
    if (got != 1 || !same(m, &again)) {
        abort();
    }
}

static void feed(pfb_parser_t *p, const uint8_t *data, size_t len)
{
    size_t i;
    pfb_msg_t m;
    for (i = 0; i < len; i++) {
        if (pfb_parse_byte(p, data[i], &m) == PFB_MSG) {
            check_roundtrip(&m);
        }
    }
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    pfb_parser_t p;
    const pfb_counters_t *c = &p.counters;
    uint32_t frames;
    pfb_parser_init(&p);
    if (size == 0) {
        return 0;
    }
    if ((data[0] & 1u) == 0) {
        feed(&p, data + 1, size - 1);
    } else {
        uint8_t raw[PFB_MAX_RAW + 8], enc[PFB_MAX_FRAME + 8];
        size_t n = size - 1 > PFB_MAX_RAW - PFB_CRC_SIZE ? PFB_MAX_RAW - PFB_CRC_SIZE : size - 1;
        uint16_t crc;
        size_t e;
        memcpy(raw, data + 1, n);
        crc = pfb_crc16(raw, n);
        raw[n] = (uint8_t)crc;
        raw[n + 1] = (uint8_t)(crc >> 8);
        e = pfb_cobs_encode(raw, n + 2, enc, sizeof enc);
        if (e == 0) {
            abort();                /* the buffer is big enough by construction */
        }
        enc[e] = 0;
        feed(&p, enc, e + 1);
        if (c->crc_errors != 0) {
            abort();                /* the CRC is valid by construction */
        }
    }
    frames = c->frames_ok + c->crc_errors + c->framing_errors + c->version_errors +
             c->unknown_types + c->malformed + c->oversize;
    if (frames > size) {
        abort();                    /* at most one outcome per delimiter */
    }
    return 0;
}
