/* Unit tests of proteus_fb, run by ctest one test name at a time: test_proteus_fb NAME. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "golden_vectors.h"
#include "proteus_fb.h"

static int failures;

#define CHECK(cond)                                                                   \
    do {                                                                              \
        if (!(cond)) {                                                                \
            fprintf(stderr, "%s:%d: CHECK failed: %s\n", __FILE__, __LINE__, #cond);  \
            failures++;                                                               \
        }                                                                             \
    } while (0)

#define N_GOLDEN (sizeof(golden_frames) / sizeof(golden_frames[0]))
#define N_REJECT (sizeof(golden_rejects) / sizeof(golden_rejects[0]))

/* Feed a buffer; return the number of messages, the last one in *last. */
static int feed(pfb_parser_t *p, const uint8_t *data, size_t len, pfb_msg_t *last,
                pfb_result_t *last_result)
{
    int n = 0;
    size_t i;
    pfb_msg_t m;
    for (i = 0; i < len; i++) {
        pfb_result_t r = pfb_parse_byte(p, data[i], &m);
        if (r != PFB_NONE && last_result) {
            *last_result = r;
        }
        if (r == PFB_MSG) {
            n++;
            if (last) {
                *last = m;
            }
        }
    }
    return n;
}

static int msg_equal(const pfb_msg_t *a, const pfb_msg_t *b)
{
    if (a->type != b->type || a->version != b->version || a->seq != b->seq) {
        return 0;
    }
    switch (a->type) {
    case PFB_TYPE_POSE: {
        const pfb_pose_t *x = &a->u.pose, *y = &b->u.pose;
        return x->t_us == y->t_us && x->x_mm == y->x_mm && x->y_mm == y->y_mm &&
               x->deck == y->deck && x->heading_cdeg == y->heading_cdeg &&
               x->confidence == y->confidence && x->status == y->status &&
               x->latency_ms == y->latency_ms;
    }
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

static void test_crc(void)
{
    const uint8_t check[] = "123456789";
    CHECK(pfb_crc16(check, 9) == 0x29B1);  /* CRC-16/CCITT-FALSE check value */
    CHECK(pfb_crc16(check, 0) == 0xFFFF);
}

static void test_cobs(void)
{
    /* The reference vectors of the COBS paper / Wikipedia, including the 254-byte cases. */
    uint8_t in[256], out[300], want[300];
    size_t i, n;
    const uint8_t v1[] = {0x11, 0x22, 0x00, 0x33}, e1[] = {0x03, 0x11, 0x22, 0x02, 0x33};
    const uint8_t v2[] = {0x11, 0x00, 0x00, 0x00}, e2[] = {0x02, 0x11, 0x01, 0x01, 0x01};
    const uint8_t v3[] = {0x00}, e3[] = {0x01, 0x01};
    n = pfb_cobs_encode(v1, sizeof v1, out, sizeof out);
    CHECK(n == sizeof e1 && memcmp(out, e1, n) == 0);
    n = pfb_cobs_encode(v2, sizeof v2, out, sizeof out);
    CHECK(n == sizeof e2 && memcmp(out, e2, n) == 0);
    n = pfb_cobs_encode(v3, sizeof v3, out, sizeof out);
    CHECK(n == sizeof e3 && memcmp(out, e3, n) == 0);
    n = pfb_cobs_encode(v3, 0, out, sizeof out);
    CHECK(n == 1 && out[0] == 0x01);

    for (i = 0; i < 254; i++) {           /* 01..FE -> FF 01..FE */
        in[i] = (uint8_t)(i + 1);
    }
    want[0] = 0xFF;
    memcpy(want + 1, in, 254);
    n = pfb_cobs_encode(in, 254, out, sizeof out);
    CHECK(n == 255 && memcmp(out, want, n) == 0);
    CHECK(pfb_cobs_encode(in, 254, out, 254) == 0);    /* no room: refused, not overrun */
    in[254] = 0xFF;                          /* 01..FF -> FF 01..FE 02 FF */
    n = pfb_cobs_encode(in, 255, out, sizeof out);
    CHECK(n == 257 && out[255] == 0x02 && out[256] == 0xFF);
    for (i = 0; i < 255; i++) {           /* 00..FE -> 01 FF 01..FE */
        in[i] = (uint8_t)i;
    }
    n = pfb_cobs_encode(in, 255, out, sizeof out);
    CHECK(n == 256 && out[0] == 0x01 && out[1] == 0xFF && out[255] == 0xFE);
}

static void test_golden_decode_reencode(void)
{
    size_t i;
    uint8_t out[PFB_MAX_FRAME];
    for (i = 0; i < N_GOLDEN; i++) {
        const golden_frame_t *g = &golden_frames[i];
        pfb_parser_t p;
        pfb_msg_t m;
        pfb_result_t r = PFB_NONE;
        size_t n;
        pfb_parser_init(&p);
        memset(&m, 0, sizeof m);
        if (feed(&p, g->frame, g->len, &m, &r) != 1 || !msg_equal(&m, &g->expect)) {
            fprintf(stderr, "golden %s: decoded wrong (result %d)\n", g->name, (int)r);
            failures++;
            continue;
        }
        n = pfb_encode(&m, out, sizeof out);
        if (n != g->len || memcmp(out, g->frame, n) != 0) {
            fprintf(stderr, "golden %s: re-encoded %u bytes differ from Python's %u\n", g->name,
                    (unsigned)n, (unsigned)g->len);
            failures++;
        }
        /* Encoding the expected struct gives the same bytes too. */
        n = pfb_encode(&g->expect, out, sizeof out);
        CHECK(n == g->len && memcmp(out, g->frame, n) == 0);
        CHECK(p.counters.frames_ok == 1 && p.counters.bytes_discarded == 0);
    }
}

static void test_golden_rejects(void)
{
    size_t i;
    for (i = 0; i < N_REJECT; i++) {
        const golden_reject_t *g = &golden_rejects[i];
        pfb_parser_t p;
        pfb_msg_t m;
        pfb_result_t r = PFB_NONE;
        int n;
        pfb_parser_init(&p);
        n = feed(&p, g->frame, g->len, &m, &r);
        if (r != g->result || n != (g->result == PFB_MSG)) {
            fprintf(stderr, "reject %s: result %d, expected %d\n", g->name, (int)r,
                    (int)g->result);
            failures++;
        }
        /* A rejected frame leaves the parser in step: the next frame decodes. */
        n = feed(&p, golden_frames[0].frame, golden_frames[0].len, &m, &r);
        CHECK(n == 1 && r == PFB_MSG && msg_equal(&m, &golden_frames[0].expect));
    }
}

static void test_newer_minor_reads_known_fields(void)
{
    const golden_reject_t *g = NULL;
    size_t i;
    pfb_parser_t p;
    pfb_msg_t m;
    for (i = 0; i < N_REJECT; i++) {
        if (strcmp(golden_rejects[i].name, "newer_minor_extra_field") == 0) {
            g = &golden_rejects[i];
        }
    }
    CHECK(g != NULL);
    if (!g) {
        return;
    }
    pfb_parser_init(&p);
    CHECK(feed(&p, g->frame, g->len, &m, NULL) == 1);
    CHECK(m.type == PFB_TYPE_POSE && m.version == 0x13 && m.seq == 29);
    CHECK(m.u.pose.t_us == 1 && m.u.pose.x_mm == 1000 && m.u.pose.y_mm == 2000);
}

/* All golden frames back to back, with garbage, idle fill and torn frames between them. */
static void test_stream_resync(void)
{
    static uint8_t stream[8192];
    size_t len = 0, i;
    uint32_t seed = 12345;
    pfb_parser_t p;
    pfb_msg_t m;
    int got = 0, k;
    pfb_parser_init(&p);
    for (i = 0; i < N_GOLDEN; i++) {
        const golden_frame_t *g = &golden_frames[i];
        /* garbage without a delimiter, then a torn half frame ended by the delimiter */
        for (k = 0; k < 9; k++) {
            seed = seed * 1103515245u + 12345u;
            stream[len++] = (uint8_t)((seed >> 16) | 1u);
        }
        memcpy(stream + len, g->frame, g->len / 2);
        len += g->len / 2;
        stream[len++] = 0x00;
        stream[len++] = 0x00;   /* idle fill */
        memcpy(stream + len, g->frame, g->len);
        len += g->len;
    }
    for (i = 0; i < len; i++) {
        pfb_result_t r = pfb_parse_byte(&p, stream[i], &m);
        if (r == PFB_MSG) {
            CHECK((size_t)got < N_GOLDEN && msg_equal(&m, &golden_frames[got].expect));
            got++;
        }
    }
    CHECK((size_t)got == N_GOLDEN);
    CHECK(p.counters.frames_ok == N_GOLDEN);
    /* two errors per round: the garbage (ended by the torn frame's leading 0x00), the torn frame */
    CHECK(p.counters.crc_errors + p.counters.framing_errors == 2 * N_GOLDEN);
}

static void test_oversize_and_bit_flips(void)
{
    pfb_parser_t p;
    pfb_msg_t m;
    uint8_t frame[PFB_MAX_FRAME];
    size_t i, len = golden_frames[0].len, bit;
    pfb_result_t r = PFB_NONE;
    /* 500 non-zero bytes: discarded as one oversize frame, buffer never overrun (ASan). */
    pfb_parser_init(&p);
    for (i = 0; i < 500; i++) {
        CHECK(pfb_parse_byte(&p, 0x05, &m) == PFB_NONE);
    }
    CHECK(pfb_parse_byte(&p, 0x00, &m) == PFB_ERR_OVERSIZE);
    CHECK(p.counters.oversize == 1 && p.counters.bytes_discarded == 500);
    /* Every single-bit flip of a pose frame is rejected (CRC-16 catches all 1-bit errors). */
    for (bit = 0; bit < (len - 1) * 8; bit++) {
        memcpy(frame, golden_frames[0].frame, len);
        frame[bit / 8] ^= (uint8_t)(1u << (bit % 8));
        pfb_parser_init(&p);
        CHECK(feed(&p, frame, len, &m, &r) == 0);
    }
}

static void test_seq_gaps(void)
{
    pfb_parser_t p;
    uint8_t buf[16];
    size_t n;
    pfb_msg_t m;
    uint16_t seqs[] = {65534, 65535, 0, 1, 5, 6};  /* wrap is not a gap; 1 -> 5 is */
    size_t i;
    pfb_parser_init(&p);
    for (i = 0; i < sizeof seqs / sizeof seqs[0]; i++) {
        n = pfb_encode_reset_history(seqs[i], buf, sizeof buf);
        CHECK(n == PFB_RESET_HISTORY_FRAME);
        CHECK(feed(&p, buf, n, &m, NULL) == 1 && m.seq == seqs[i]);
    }
    CHECK(p.counters.seq_gaps == 1);
}

static void test_encoder_commands_and_limits(void)
{
    uint8_t buf[PFB_MAX_FRAME];
    pfb_parser_t p;
    pfb_msg_t m;
    size_t n;
    pfb_parser_init(&p);
    n = pfb_encode_deck_hint(7, 2, buf, sizeof buf);
    CHECK(n == PFB_DECK_HINT_FRAME && feed(&p, buf, n, &m, NULL) == 1);
    CHECK(m.type == PFB_TYPE_DECK_HINT && m.seq == 7 && m.u.deck_hint == 2);
    n = pfb_encode_set_rate(8, 500, buf, sizeof buf);
    CHECK(n == PFB_SET_RATE_FRAME && feed(&p, buf, n, &m, NULL) == 1);
    CHECK(m.type == PFB_TYPE_SET_RATE && m.u.rate_chz == 500);
    CHECK(pfb_encode_set_rate(8, 500, buf, PFB_SET_RATE_FRAME - 1) == 0);  /* too small */
    memset(&m, 0, sizeof m);
    m.type = 0x7E;
    CHECK(pfb_encode(&m, buf, sizeof buf) == 0);                           /* unknown type */
    m.type = PFB_TYPE_POSE;
    m.u.pose.status = 3;
    CHECK(pfb_encode(&m, buf, sizeof buf) == 0);                           /* reserved */
    m.u.pose.status = 0;
    m.u.pose.heading_cdeg = 36000;
    CHECK(pfb_encode(&m, buf, sizeof buf) == 0);                           /* out of range */
    m.u.pose.heading_cdeg = PFB_HEADING_UNKNOWN;
    CHECK(pfb_encode(&m, buf, sizeof buf) == PFB_POSE_FRAME);
    CHECK(PFB_ENCODED_SIZE(PFB_HEADER_SIZE + PFB_POSE_PAYLOAD + PFB_CRC_SIZE) == PFB_POSE_FRAME);
    CHECK(PFB_ENCODED_SIZE(PFB_HEADER_SIZE + PFB_HEARTBEAT_PAYLOAD + PFB_CRC_SIZE) ==
          PFB_HEARTBEAT_FRAME);
}

static const struct {
    const char *name;
    void (*fn)(void);
} tests[] = {
    {"crc", test_crc},
    {"cobs", test_cobs},
    {"golden_decode_reencode", test_golden_decode_reencode},
    {"golden_rejects", test_golden_rejects},
    {"newer_minor", test_newer_minor_reads_known_fields},
    {"stream_resync", test_stream_resync},
    {"oversize_bit_flips", test_oversize_and_bit_flips},
    {"seq_gaps", test_seq_gaps},
    {"encoder", test_encoder_commands_and_limits},
};

/* The golden frames with garbage and torn frames between them: the example firmware's input. */
static int write_stream(const char *path)
{
    FILE *f = fopen(path, "wb");
    size_t i;
    if (!f) {
        return 1;
    }
    for (i = 0; i < N_GOLDEN; i++) {
        fwrite("\x13\x37garbage", 1, 9, f);
        fwrite(golden_frames[i].frame, 1, golden_frames[i].len / 2, f);
        fputc(0, f);
        fwrite(golden_frames[i].frame, 1, golden_frames[i].len, f);
    }
    return fclose(f) != 0;
}

/* Plain COBS decoder for the test side (the library decodes byte by byte instead). */
static size_t cobs_decode(const uint8_t *in, size_t len, uint8_t *out, size_t cap)
{
    size_t i = 0, o = 0, k;
    while (i < len) {
        uint8_t code = in[i++];
        for (k = 1; k < code && i < len && o < cap; k++) {
            out[o++] = in[i++];
        }
        if (code != 0xFF && i < len && o < cap) {
            out[o++] = 0;
        }
    }
    return o;
}

/* libFuzzer seeds: each golden frame in both modes of fuzz_parser.c. */
static int write_seeds(const char *dir)
{
    char path[1024];
    size_t i;
    for (i = 0; i < N_GOLDEN; i++) {
        const golden_frame_t *g = &golden_frames[i];
        uint8_t raw[PFB_MAX_RAW + 1];
        size_t n;
        FILE *f;
        snprintf(path, sizeof path, "%s/stream_%s", dir, g->name);
        if (!(f = fopen(path, "wb"))) {
            return 1;
        }
        fputc(0, f);
        fwrite(g->frame, 1, g->len, f);
        fwrite(g->frame, 1, g->len / 2, f);
        fputc(0, f);
        fwrite(g->frame, 1, g->len, f);
        fclose(f);
        /* mode 1: header + payload, the harness adds the CRC and COBS */
        raw[0] = 1;
        n = cobs_decode(g->frame, g->len - 1, raw + 1, sizeof raw - 1);
        snprintf(path, sizeof path, "%s/raw_%s", dir, g->name);
        if (n < PFB_HEADER_SIZE + PFB_CRC_SIZE || !(f = fopen(path, "wb"))) {
            return 1;
        }
        fwrite(raw, 1, n - PFB_CRC_SIZE + 1, f);
        fclose(f);
    }
    return 0;
}

int main(int argc, char **argv)
{
    size_t i;
    int ran = 0;
    if (argc == 3 && strcmp(argv[1], "--write-stream") == 0) {
        return write_stream(argv[2]);
    }
    if (argc == 3 && strcmp(argv[1], "--write-seeds") == 0) {
        return write_seeds(argv[2]);
    }
    for (i = 0; i < sizeof tests / sizeof tests[0]; i++) {
        if (argc < 2 || strcmp(argv[1], tests[i].name) == 0) {
            tests[i].fn();
            ran++;
        }
    }
    if (!ran) {
        fprintf(stderr, "no test named %s\n", argv[1]);
        return 2;
    }
    printf("%d test(s), %d failure(s), parser state %u bytes\n", ran, failures,
           (unsigned)sizeof(pfb_parser_t));
    return failures ? EXIT_FAILURE : EXIT_SUCCESS;
}
