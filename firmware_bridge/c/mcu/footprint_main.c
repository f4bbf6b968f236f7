/*
 * The smallest controller firmware the footprint build links: it owns one parser, feeds it the
 * bytes of a receive register, keeps the last pose and sends the three commands. Linked with
 * --gc-sections, the image holds this loop, the library functions it reaches, and the
 * libgcc/newlib-nano routines those call; no vector table, startup code or HAL.
 */
#include "proteus_fb.h"

/* Stand-in UART data register (receive on read, transmit on write). */
#define UART_DR (*(volatile uint8_t *)0x40004000u)

static pfb_parser_t parser;
static pfb_msg_t msg;
static pfb_pose_t last_pose;
static uint8_t tx[PFB_SET_RATE_FRAME];
static uint16_t tx_seq;

static void send(size_t n)
{
    size_t i;
    for (i = 0; i < n; i++) {
        UART_DR = tx[i];
    }
}

void pfb_footprint_entry(void);

void pfb_footprint_entry(void)
{
    pfb_parser_init(&parser);
    send(pfb_encode_reset_history(tx_seq++, tx, sizeof tx));
    send(pfb_encode_set_rate(tx_seq++, 500, tx, sizeof tx));
    for (;;) {
        if (pfb_parse_byte(&parser, UART_DR, &msg) != PFB_MSG) {
            continue;
        }
        if (msg.type == PFB_TYPE_POSE) {
            last_pose = msg.u.pose;
            if (last_pose.status == PFB_STATUS_LOST) {
                send(pfb_encode_deck_hint(tx_seq++, PFB_DECK_UNKNOWN, tx, sizeof tx));
            }
        }
    }
}
