/* Frames encoded by the C library, for the Python decoder to check (tests/firmware_bridge).
 * One line per frame: the frame in hex, then the fields C meant to send as key=value. */
#include <stdio.h>
#include <string.h>

#include "proteus_fb.h"

static void emit(const pfb_msg_t *m)
{
    uint8_t buf[PFB_MAX_FRAME];
    size_t n = pfb_encode(m, buf, sizeof buf), i;
    if (n == 0) {
        fprintf(stderr, "pfb_encode failed for type 0x%02x\n", m->type);
        return;
    }
    for (i = 0; i < n; i++) {
        printf("%02x", buf[i]);
    }
    printf(" type=%u seq=%u", m->type, m->seq);
    switch (m->type) {
    case PFB_TYPE_POSE:
        printf(" t_us=%llu x_mm=%ld y_mm=%ld deck=%u heading_cdeg=%u confidence=%u status=%u"
               " latency_ms=%u", (unsigned long long)m->u.pose.t_us, (long)m->u.pose.x_mm,
               (long)m->u.pose.y_mm, m->u.pose.deck, m->u.pose.heading_cdeg,
               m->u.pose.confidence, m->u.pose.status, m->u.pose.latency_ms);
        break;
    case PFB_TYPE_HEARTBEAT:
        printf(" uptime_s=%lu state=%u software_version=%s bundle_version=%s",
               (unsigned long)m->u.heartbeat.uptime_s, m->u.heartbeat.state,
               m->u.heartbeat.software_version, m->u.heartbeat.bundle_version);
        break;
    case PFB_TYPE_ACK:
        printf(" acked_type=%u acked_seq=%u result=%u", m->u.ack.acked_type, m->u.ack.acked_seq,
               m->u.ack.result);
        break;
    case PFB_TYPE_DECK_HINT: printf(" deck=%u", m->u.deck_hint); break;
    case PFB_TYPE_SET_RATE: printf(" rate_chz=%u", m->u.rate_chz); break;
    default: break;
    }
    printf("\n");
}

int main(void)
{
    pfb_msg_t m;
    uint16_t seq = 65530;   /* crosses the wrap-around */
    int i;

    memset(&m, 0, sizeof m);
    m.type = PFB_TYPE_RESET_HISTORY;
    m.seq = seq++;
    emit(&m);
    for (i = 0; i < 3; i++) {
        m.type = PFB_TYPE_DECK_HINT;
        m.seq = seq++;
        m.u.deck_hint = (uint8_t)(i == 2 ? (int)PFB_DECK_UNKNOWN : i);
        emit(&m);
    }
    m.type = PFB_TYPE_SET_RATE;
    m.seq = seq++;
    m.u.rate_chz = 250;
    emit(&m);
    m.seq = seq++;
    m.u.rate_chz = 0;
    emit(&m);

    memset(&m, 0, sizeof m);
    m.type = PFB_TYPE_POSE;
    m.seq = seq++;
    m.u.pose.t_us = 987654321012ULL;
    m.u.pose.x_mm = -123456;
    m.u.pose.y_mm = 75250;
    m.u.pose.deck = 3;
    m.u.pose.heading_cdeg = 9000;
    m.u.pose.confidence = 200;
    m.u.pose.status = PFB_STATUS_COARSE;
    m.u.pose.latency_ms = 61;
    emit(&m);
    m.seq = seq++;
    m.u.pose.x_mm = PFB_POS_UNKNOWN;
    m.u.pose.y_mm = PFB_POS_UNKNOWN;
    m.u.pose.heading_cdeg = PFB_HEADING_UNKNOWN;
    m.u.pose.deck = PFB_DECK_UNKNOWN;
    m.u.pose.status = PFB_STATUS_LOST;
    emit(&m);

    memset(&m, 0, sizeof m);
    m.type = PFB_TYPE_HEARTBEAT;
    m.seq = seq++;
    m.u.heartbeat.uptime_s = 86400;
    m.u.heartbeat.state = PFB_STATE_DEGRADED;
    strcpy(m.u.heartbeat.software_version, "c-demo-1.0");
    strcpy(m.u.heartbeat.bundle_version, "0123456789abcdef");
    emit(&m);

    memset(&m, 0, sizeof m);
    m.type = PFB_TYPE_ACK;
    m.seq = seq++;
    m.u.ack.acked_type = PFB_TYPE_SET_RATE;
    m.u.ack.acked_seq = 65535;
    m.u.ack.result = PFB_ACK_REJECTED;
    emit(&m);
    return 0;
}
