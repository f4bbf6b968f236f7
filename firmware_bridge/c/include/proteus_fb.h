/*
 * proteus_fb: the proteus-edge serial protocol (v1.0) for controller and headset firmware.
 *
 * C99, no dynamic memory, no dependencies beyond <stdint.h>, <stddef.h> and <string.h>.
 * Spec: firmware_bridge/PROTOCOL.md. Byte-identical to the Python codec (golden vectors).
 *
 * Receiving: one pfb_parser_t per UART; call pfb_parse_byte() for every received byte, from the
 * RX interrupt if you like (constant work per byte, the frame is checked at its 0x00 delimiter).
 * It returns PFB_MSG when *msg holds a decoded message. One parser must not be fed from two
 * contexts at once.
 *
 * Sending: pfb_encode() writes one complete frame (0x00, COBS bytes, 0x00) into a caller buffer;
 * the pfb_encode_<command>() helpers build the inbound commands.
 */
#ifndef PROTEUS_FB_H
#define PROTEUS_FB_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define PFB_VERSION_MAJOR 1
#define PFB_VERSION_MINOR 0
#define PFB_VERSION_BYTE ((PFB_VERSION_MAJOR << 4) | PFB_VERSION_MINOR)

#define PFB_HEADER_SIZE 5
#define PFB_CRC_SIZE 2

/* The largest payload this parser buffers; longer frames are skipped (counted as oversize).
 * 64 holds every v1.0 message with room for fields a newer minor version may append. */
#ifndef PFB_MAX_PAYLOAD
#define PFB_MAX_PAYLOAD 64
#endif
#if PFB_MAX_PAYLOAD < 37 || PFB_MAX_PAYLOAD > 255
#error "PFB_MAX_PAYLOAD must be 37..255 (the heartbeat payload is 37 bytes)"
#endif
#define PFB_MAX_RAW (PFB_HEADER_SIZE + PFB_MAX_PAYLOAD + PFB_CRC_SIZE)
/* Bytes on the wire for a raw frame of n bytes: COBS overhead plus the two delimiters. */
#define PFB_ENCODED_SIZE(n) ((n) + (n) / 254 + 1 + 2)
#define PFB_MAX_FRAME PFB_ENCODED_SIZE(PFB_MAX_RAW)

/* Message types. 0x01..0x0F edge -> controller, 0x10..0x1F controller -> edge. */
enum {
    PFB_TYPE_POSE = 0x01,
    PFB_TYPE_HEARTBEAT = 0x02,
    PFB_TYPE_ACK = 0x03,
    PFB_TYPE_RESET_HISTORY = 0x10,
    PFB_TYPE_DECK_HINT = 0x11,
    PFB_TYPE_SET_RATE = 0x12
};

/* Payload sizes of v1.0 and frame sizes on the wire (both delimiters included). */
enum {
    PFB_POSE_PAYLOAD = 23, PFB_HEARTBEAT_PAYLOAD = 37, PFB_ACK_PAYLOAD = 4,
    PFB_RESET_HISTORY_PAYLOAD = 0, PFB_DECK_HINT_PAYLOAD = 1, PFB_SET_RATE_PAYLOAD = 2,
    PFB_POSE_FRAME = 33, PFB_HEARTBEAT_FRAME = 47, PFB_ACK_FRAME = 14,
    PFB_RESET_HISTORY_FRAME = 10, PFB_DECK_HINT_FRAME = 11, PFB_SET_RATE_FRAME = 12
};

enum { PFB_STATUS_OK = 0, PFB_STATUS_COARSE = 1, PFB_STATUS_LOST = 2 };
enum {
    PFB_STATE_STARTING = 0, PFB_STATE_TRACKING = 1, PFB_STATE_LOST = 2,
    PFB_STATE_DEGRADED = 3, PFB_STATE_PAUSED = 4, PFB_STATE_ERROR = 5
};
enum { PFB_ACK_OK = 0, PFB_ACK_REJECTED = 1, PFB_ACK_UNSUPPORTED = 2 };

#define PFB_DECK_UNKNOWN 255u          /* no deck known; in DECK_HINT: clear the hint */
#define PFB_HEADING_UNKNOWN 0xFFFFu
#define PFB_POS_UNKNOWN INT32_MIN      /* x_mm/y_mm: no position (status lost) */
#define PFB_VERSION_STR_SIZE 16

typedef struct {
    uint64_t t_us;          /* edge device clock, microseconds */
    int32_t x_mm;           /* ship frame, millimetres, deck offset applied */
    int32_t y_mm;
    uint8_t deck;           /* deck id, PFB_DECK_UNKNOWN if none */
    uint16_t heading_cdeg;  /* 0..35999 centi-degrees clockwise from ship +x, or UNKNOWN */
    uint8_t confidence;     /* 0..255 maps to 0..1 */
    uint8_t status;         /* PFB_STATUS_* */
    uint16_t latency_ms;    /* camera exposure to frame sent, saturating */
} pfb_pose_t;

typedef struct {
    uint32_t uptime_s;
    uint8_t state;          /* PFB_STATE_*; unknown values may appear from newer senders */
    char software_version[PFB_VERSION_STR_SIZE + 1];  /* NUL terminated */
    char bundle_version[PFB_VERSION_STR_SIZE + 1];
} pfb_heartbeat_t;

typedef struct {
    uint8_t acked_type;
    uint16_t acked_seq;
    uint8_t result;         /* PFB_ACK_* */
} pfb_ack_t;

typedef struct {
    uint8_t type;           /* PFB_TYPE_* */
    uint8_t version;        /* version byte of the received frame */
    uint16_t seq;
    union {
        pfb_pose_t pose;
        pfb_heartbeat_t heartbeat;
        pfb_ack_t ack;
        uint8_t deck_hint;          /* deck id or PFB_DECK_UNKNOWN */
        uint16_t rate_chz;          /* SET_RATE, centi-hertz: 500 = 5 Hz, 0 = pause poses */
    } u;
} pfb_msg_t;

typedef struct {
    uint32_t frames_ok;
    uint32_t crc_errors;
    uint32_t framing_errors;    /* bad COBS, too short, length field mismatch */
    uint32_t version_errors;    /* another major version */
    uint32_t unknown_types;     /* well-formed, skipped */
    uint32_t malformed;         /* known type, wrong payload size or reserved value */
    uint32_t oversize;          /* longer than PFB_MAX_PAYLOAD allows */
    uint32_t bytes_discarded;   /* wire bytes of frames not delivered */
    uint32_t seq_gaps;          /* sequence discontinuities (lost frames or sender restart) */
} pfb_counters_t;

typedef struct {
    uint8_t buf[PFB_MAX_RAW];   /* COBS-decoded frame so far */
    uint16_t len;
    uint16_t wire_len;          /* encoded bytes of the current frame */
    uint16_t crc;               /* over buf[0 .. len-3]: lags two bytes behind */
    uint16_t last_seq;
    uint8_t block_left;         /* data bytes left in the current COBS block */
    uint8_t block_code;         /* code byte of the current block, 0 before the first */
    uint8_t overflow;
    uint8_t have_seq;
    pfb_counters_t counters;
} pfb_parser_t;

typedef enum {
    PFB_NONE = 0,               /* byte consumed, no frame ended */
    PFB_MSG = 1,                /* *msg holds a message */
    PFB_ERR_FRAMING = -1,
    PFB_ERR_CRC = -2,
    PFB_ERR_VERSION = -3,
    PFB_ERR_UNKNOWN_TYPE = -4,
    PFB_ERR_MALFORMED = -5,
    PFB_ERR_OVERSIZE = -6
} pfb_result_t;

void pfb_parser_init(pfb_parser_t *p);
pfb_result_t pfb_parse_byte(pfb_parser_t *p, uint8_t byte, pfb_msg_t *msg);

/* Writes the frame for msg (msg->version is ignored: this library's version is sent).
 * Returns its length, or 0 if the type is unknown, a field is invalid or cap is too small. */
size_t pfb_encode(const pfb_msg_t *msg, uint8_t *out, size_t cap);
size_t pfb_encode_reset_history(uint16_t seq, uint8_t *out, size_t cap);
size_t pfb_encode_deck_hint(uint16_t seq, uint8_t deck, uint8_t *out, size_t cap);
size_t pfb_encode_set_rate(uint16_t seq, uint16_t rate_chz, uint8_t *out, size_t cap);

/* Building blocks, exposed for tests and for bridging to other links. */
uint16_t pfb_crc16(const uint8_t *data, size_t len);
uint16_t pfb_crc16_update(uint16_t crc, uint8_t byte);
size_t pfb_cobs_encode(const uint8_t *in, size_t len, uint8_t *out, size_t cap);

#ifdef __cplusplus
}
#endif
#endif /* PROTEUS_FB_H */
