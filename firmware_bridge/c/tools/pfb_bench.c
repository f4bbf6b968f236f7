/* C decode throughput: parse a buffer of back-to-back POSE and HEARTBEAT frames (5:1, as on the
 * link) byte by byte. Prints one JSON object. Usage: pfb_bench [MEGABYTES] */
#define _POSIX_C_SOURCE 199309L  /* clock_gettime under -std=c99 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "proteus_fb.h"

static double now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

int main(int argc, char **argv)
{
    double mb = argc > 1 ? atof(argv[1]) : 64.0, t0, best = 1e9;
    size_t cap = 1 << 20, len = 0, i, total = (size_t)(mb * 1048576.0), done;
    uint8_t *buf = malloc(cap);
    pfb_msg_t m;
    pfb_parser_t p;
    unsigned long msgs = 0;
    uint16_t seq = 0;
    int rep;
    if (!buf) {
        return 1;
    }
    memset(&m, 0, sizeof m);
    while (len + 64 < cap) {
        if (seq % 6 == 5) {
            m.type = PFB_TYPE_HEARTBEAT;
            m.u.heartbeat.uptime_s = seq;
            strcpy(m.u.heartbeat.software_version, "0.1.0");
            strcpy(m.u.heartbeat.bundle_version, "bench");
        } else {
            memset(&m.u, 0, sizeof m.u);
            m.type = PFB_TYPE_POSE;
            m.u.pose.t_us = 200000ull * seq;
            m.u.pose.x_mm = 1000 + seq;
            m.u.pose.y_mm = -25000 + seq;
            m.u.pose.deck = 1;
            m.u.pose.heading_cdeg = (uint16_t)(seq % 36000u);
            m.u.pose.confidence = 200;
        }
        m.seq = seq++;
        len += pfb_encode(&m, buf + len, cap - len);
    }
    for (rep = 0; rep < 3; rep++) {       /* best of three: the machine is shared */
        pfb_parser_init(&p);
        msgs = 0;
        t0 = now_s();
        for (done = 0; done < total; done += len) {
            for (i = 0; i < len; i++) {
                msgs += pfb_parse_byte(&p, buf[i], &m) == PFB_MSG;
            }
        }
        t0 = now_s() - t0;
        if (t0 < best) {
            best = t0;
        }
    }
    if (p.counters.frames_ok != msgs || p.counters.crc_errors) {
        fprintf(stderr, "pfb_bench: decode errors\n");
        return 1;
    }
    printf("{\"bytes\": %lu, \"seconds\": %.6f, \"mb_per_s\": %.2f, \"frames_per_s\": %.0f, "
           "\"parser_state_bytes\": %u, \"max_payload\": %d}\n", (unsigned long)done, best,
           (double)done / best / 1e6, (double)msgs / best, (unsigned)sizeof(pfb_parser_t),
           PFB_MAX_PAYLOAD);
    free(buf);
    return 0;
}
