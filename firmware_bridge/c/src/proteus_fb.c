/* proteus_fb: parser and encoder of the proteus-edge serial protocol. See proteus_fb.h. */
#include "proteus_fb.h"

#include <string.h>

/* ------------------------------------------------------------------ CRC and COBS */

uint16_t pfb_crc16_update(uint16_t crc, uint8_t byte)
{
    /* CRC-16/CCITT-FALSE, bitwise: no 512-byte table in flash, 8 shifts per byte. */
    uint32_t c = (uint32_t)crc ^ ((uint32_t)byte << 8);
    int i;
    for (i = 0; i < 8; i++) {
        c = (c & 0x8000u) ? (c << 1) ^ 0x1021u : c << 1;
    }
    return (uint16_t)(c & 0xFFFFu);
}

uint16_t pfb_crc16(const uint8_t *data, size_t len)
{
    uint16_t crc = 0xFFFFu;
    size_t i;
    for (i = 0; i < len; i++) {
        crc = pfb_crc16_update(crc, data[i]);
    }
    return crc;
}

size_t pfb_cobs_encode(const uint8_t *in, size_t len, uint8_t *out, size_t cap)
{
    /* Canonical COBS: a full block (0xFF) that ends the data is not followed by a 0x01. */
    size_t code_pos = 0, o = 1, i;
    uint8_t code = 1;
    int open = 1;   /* out[code_pos] is reserved for the current block's code */
    if (cap == 0) {
        return 0;
    }
    for (i = 0; i < len; i++) {
        if (in[i] != 0) {
            if (o >= cap) {
                return 0;
            }
            out[o++] = in[i];
            code++;
        }
        if (in[i] == 0 || code == 0xFF) {
            out[code_pos] = code;
            code = 1;
            open = (in[i] == 0 || i + 1 < len);
            if (open) {
                if (o >= cap) {
                    return 0;
                }
                code_pos = o++;
            }
        }
    }
    if (open) {
        out[code_pos] = code;
    }
    return o;
}

/* ------------------------------------------------------------------ little-endian fields */

static uint16_t get16(const uint8_t *b) { return (uint16_t)(b[0] | (b[1] << 8)); }

static uint32_t get32(const uint8_t *b)
{
    return (uint32_t)b[0] | ((uint32_t)b[1] << 8) | ((uint32_t)b[2] << 16) | ((uint32_t)b[3] << 24);
}

static uint64_t get64(const uint8_t *b) { return (uint64_t)get32(b) | ((uint64_t)get32(b + 4) << 32); }

static void put16(uint8_t *b, uint16_t v)
{
    b[0] = (uint8_t)v;
    b[1] = (uint8_t)(v >> 8);
}

static void put32(uint8_t *b, uint32_t v)
{
    put16(b, (uint16_t)v);
    put16(b + 2, (uint16_t)(v >> 16));
}

static void put64(uint8_t *b, uint64_t v)
{
    put32(b, (uint32_t)v);
    put32(b + 4, (uint32_t)(v >> 32));
}

/* int32 <-> two's complement bytes without implementation-defined conversions */
static int32_t to_i32(uint32_t u)
{
    return (u & 0x80000000u) ? (int32_t)(u - 0x80000000u) - 0x7FFFFFFF - 1 : (int32_t)u;
}

static uint32_t from_i32(int32_t v) { return (uint32_t)v; }

/* ------------------------------------------------------------------ parser */

static void frame_reset(pfb_parser_t *p)
{
    p->len = 0;
    p->wire_len = 0;
    p->crc = 0xFFFFu;
    p->block_left = 0;
    p->block_code = 0;
    p->overflow = 0;
}

void pfb_parser_init(pfb_parser_t *p)
{
    memset(p, 0, sizeof(*p));
    frame_reset(p);
}

static void push(pfb_parser_t *p, uint8_t b)
{
    if (p->len >= PFB_MAX_RAW) {
        p->overflow = 1;
        return;
    }
    /* The last two bytes are the CRC itself, so the running CRC lags two bytes behind. */
    if (p->len >= 2) {
        p->crc = pfb_crc16_update(p->crc, p->buf[p->len - 2]);
    }
    p->buf[p->len++] = b;
}

static size_t payload_size(uint8_t type)
{
    switch (type) {
    case PFB_TYPE_POSE: return PFB_POSE_PAYLOAD;
    case PFB_TYPE_HEARTBEAT: return PFB_HEARTBEAT_PAYLOAD;
    case PFB_TYPE_ACK: return PFB_ACK_PAYLOAD;
    case PFB_TYPE_RESET_HISTORY: return PFB_RESET_HISTORY_PAYLOAD;
    case PFB_TYPE_DECK_HINT: return PFB_DECK_HINT_PAYLOAD;
    case PFB_TYPE_SET_RATE: return PFB_SET_RATE_PAYLOAD;
    default: return (size_t)-1;
    }
}

static void copy_str(char *dst, const uint8_t *src)
{
    size_t i;
    for (i = 0; i < PFB_VERSION_STR_SIZE && src[i] != 0; i++) {
        dst[i] = (char)src[i];
    }
    memset(dst + i, 0, PFB_VERSION_STR_SIZE + 1 - i);
}

static pfb_result_t unpack(const uint8_t *pl, uint8_t type, pfb_msg_t *msg)
{
    switch (type) {
    case PFB_TYPE_POSE:
        if ((pl[20] & 0x03u) == 3u) {
            return PFB_ERR_MALFORMED;   /* status 3 is reserved */
        }
        if (get16(pl + 17) >= 36000u && get16(pl + 17) != PFB_HEADING_UNKNOWN) {
            return PFB_ERR_MALFORMED;   /* heading out of range */
        }
        msg->u.pose.t_us = get64(pl);
        msg->u.pose.x_mm = to_i32(get32(pl + 8));
        msg->u.pose.y_mm = to_i32(get32(pl + 12));
        msg->u.pose.deck = pl[16];
        msg->u.pose.heading_cdeg = get16(pl + 17);
        msg->u.pose.confidence = pl[19];
        msg->u.pose.status = (uint8_t)(pl[20] & 0x03u);  /* upper bits reserved, ignored */
        msg->u.pose.latency_ms = get16(pl + 21);
        break;
    case PFB_TYPE_HEARTBEAT:
        msg->u.heartbeat.uptime_s = get32(pl);
        msg->u.heartbeat.state = pl[4];
        copy_str(msg->u.heartbeat.software_version, pl + 5);
        copy_str(msg->u.heartbeat.bundle_version, pl + 5 + PFB_VERSION_STR_SIZE);
        break;
    case PFB_TYPE_ACK:
        msg->u.ack.acked_type = pl[0];
        msg->u.ack.acked_seq = get16(pl + 1);
        msg->u.ack.result = pl[3];
        break;
    case PFB_TYPE_DECK_HINT:
        msg->u.deck_hint = pl[0];
        break;
    case PFB_TYPE_SET_RATE:
        msg->u.rate_chz = get16(pl);
        break;
    default: /* RESET_HISTORY has no payload */
        break;
    }
    return PFB_MSG;
}

static pfb_result_t finish(pfb_parser_t *p, pfb_msg_t *msg)
{
    pfb_counters_t *c = &p->counters;
    size_t plen, want;
    uint16_t seq;
    pfb_result_t r;

    if (p->overflow) {
        c->oversize++;
        return PFB_ERR_OVERSIZE;
    }
    if (p->block_left != 0 || p->len < PFB_HEADER_SIZE + PFB_CRC_SIZE) {
        c->framing_errors++;
        return PFB_ERR_FRAMING;
    }
    if (get16(p->buf + p->len - 2) != p->crc) {
        c->crc_errors++;
        return PFB_ERR_CRC;
    }
    if ((p->buf[0] >> 4) != PFB_VERSION_MAJOR) {
        c->version_errors++;
        return PFB_ERR_VERSION;
    }
    plen = (size_t)p->len - PFB_HEADER_SIZE - PFB_CRC_SIZE;
    if (p->buf[4] != plen) {
        c->framing_errors++;
        return PFB_ERR_FRAMING;
    }
    seq = get16(p->buf + 2);
    if (p->have_seq && seq != (uint16_t)(p->last_seq + 1u)) {
        c->seq_gaps++;
    }
    p->have_seq = 1;
    p->last_seq = seq;

    want = payload_size(p->buf[1]);
    if (want == (size_t)-1) {
        c->unknown_types++;
        return PFB_ERR_UNKNOWN_TYPE;
    }
    /* A newer minor version may append fields: read ours, ignore the rest. */
    if (plen != want && !(plen > want && (p->buf[0] & 0x0Fu) > PFB_VERSION_MINOR)) {
        c->malformed++;
        return PFB_ERR_MALFORMED;
    }
    r = unpack(p->buf + PFB_HEADER_SIZE, p->buf[1], msg);
    if (r != PFB_MSG) {
        c->malformed++;
        return r;
    }
    msg->type = p->buf[1];
    msg->version = p->buf[0];
    msg->seq = seq;
    c->frames_ok++;
    return PFB_MSG;
}

pfb_result_t pfb_parse_byte(pfb_parser_t *p, uint8_t byte, pfb_msg_t *msg)
{
    pfb_result_t r;
    if (byte != 0) {
        if (p->wire_len < UINT16_MAX) {
            p->wire_len++;
        }
        if (p->block_left == 0) {
            /* A code byte. Every block but a full one (0xFF) ended with a zero. */
            if (p->block_code != 0 && p->block_code != 0xFF) {
                push(p, 0);
            }
            p->block_code = byte;
            p->block_left = (uint8_t)(byte - 1u);
        } else {
            push(p, byte);
            p->block_left--;
        }
        return PFB_NONE;
    }
    if (p->wire_len == 0) {
        return PFB_NONE;    /* 0x00 0x00: idle fill between frames */
    }
    r = finish(p, msg);
    if (r != PFB_MSG) {
        p->counters.bytes_discarded += p->wire_len;
    }
    frame_reset(p);
    return r;
}

/* ------------------------------------------------------------------ encoder */

static size_t frame(uint8_t type, uint16_t seq, const uint8_t *payload, size_t plen,
                    uint8_t *out, size_t cap)
{
    uint8_t raw[PFB_HEADER_SIZE + PFB_HEARTBEAT_PAYLOAD + PFB_CRC_SIZE];
    size_t n;
    raw[0] = PFB_VERSION_BYTE;
    raw[1] = type;
    put16(raw + 2, seq);
    raw[4] = (uint8_t)plen;
    if (plen) {
        memcpy(raw + PFB_HEADER_SIZE, payload, plen);
    }
    put16(raw + PFB_HEADER_SIZE + plen, pfb_crc16(raw, PFB_HEADER_SIZE + plen));
    /* A leading delimiter too: noise before the frame then never costs the frame. */
    if (cap < 2) {
        return 0;
    }
    out[0] = 0;
    n = pfb_cobs_encode(raw, PFB_HEADER_SIZE + plen + PFB_CRC_SIZE, out + 1, cap - 1);
    if (n == 0 || n + 1 >= cap) {
        return 0;
    }
    out[n + 1] = 0;
    return n + 2;
}

static size_t str_field(uint8_t *dst, const char *s)
{
    size_t i;
    for (i = 0; i < PFB_VERSION_STR_SIZE && s[i] != 0; i++) {
        dst[i] = (uint8_t)s[i];
    }
    if (i < PFB_VERSION_STR_SIZE) {
        memset(dst + i, 0, PFB_VERSION_STR_SIZE - i);
    }
    return PFB_VERSION_STR_SIZE;
}

size_t pfb_encode(const pfb_msg_t *msg, uint8_t *out, size_t cap)
{
    uint8_t pl[PFB_HEARTBEAT_PAYLOAD];
    size_t plen = 0;
    switch (msg->type) {
    case PFB_TYPE_POSE: {
        const pfb_pose_t *ps = &msg->u.pose;
        if (ps->status > PFB_STATUS_LOST ||
            (ps->heading_cdeg >= 36000u && ps->heading_cdeg != PFB_HEADING_UNKNOWN)) {
            return 0;
        }
        put64(pl, ps->t_us);
        put32(pl + 8, from_i32(ps->x_mm));
        put32(pl + 12, from_i32(ps->y_mm));
        pl[16] = ps->deck;
        put16(pl + 17, ps->heading_cdeg);
        pl[19] = ps->confidence;
        pl[20] = ps->status;
        put16(pl + 21, ps->latency_ms);
        plen = PFB_POSE_PAYLOAD;
        break;
    }
    case PFB_TYPE_HEARTBEAT:
        put32(pl, msg->u.heartbeat.uptime_s);
        pl[4] = msg->u.heartbeat.state;
        str_field(pl + 5, msg->u.heartbeat.software_version);
        str_field(pl + 5 + PFB_VERSION_STR_SIZE, msg->u.heartbeat.bundle_version);
        plen = PFB_HEARTBEAT_PAYLOAD;
        break;
    case PFB_TYPE_ACK:
        pl[0] = msg->u.ack.acked_type;
        put16(pl + 1, msg->u.ack.acked_seq);
        pl[3] = msg->u.ack.result;
        plen = PFB_ACK_PAYLOAD;
        break;
    case PFB_TYPE_RESET_HISTORY:
        break;
    case PFB_TYPE_DECK_HINT:
        pl[0] = msg->u.deck_hint;
        plen = PFB_DECK_HINT_PAYLOAD;
        break;
    case PFB_TYPE_SET_RATE:
        put16(pl, msg->u.rate_chz);
        plen = PFB_SET_RATE_PAYLOAD;
        break;
    default:
        return 0;
    }
    return frame(msg->type, msg->seq, pl, plen, out, cap);
}

size_t pfb_encode_reset_history(uint16_t seq, uint8_t *out, size_t cap)
{
    return frame(PFB_TYPE_RESET_HISTORY, seq, NULL, 0, out, cap);
}

size_t pfb_encode_deck_hint(uint16_t seq, uint8_t deck, uint8_t *out, size_t cap)
{
    return frame(PFB_TYPE_DECK_HINT, seq, &deck, 1, out, cap);
}

size_t pfb_encode_set_rate(uint16_t seq, uint16_t rate_chz, uint8_t *out, size_t cap)
{
    uint8_t pl[2];
    put16(pl, rate_chz);
    return frame(PFB_TYPE_SET_RATE, seq, pl, 2, out, cap);
}
