/* Host HAL: replays a captured byte stream as the UART, with a clock that advances as a 9600-baud
 * line would (10 bits per byte), and writes transmitted bytes to a file. */
#include <stdio.h>

#include "hal.h"

static FILE *rx;
static FILE *tx;
static uint32_t bytes_in;

int hal_host_open(const char *rx_path, const char *tx_path)
{
    rx = rx_path ? fopen(rx_path, "rb") : stdin;
    tx = tx_path ? fopen(tx_path, "wb") : NULL;
    return rx != NULL && (tx_path == NULL || tx != NULL);
}

void hal_host_close(void)
{
    if (rx && rx != stdin) {
        fclose(rx);
    }
    if (tx) {
        fclose(tx);
    }
}

int hal_uart_read(uint8_t *byte)
{
    int c = fgetc(rx);
    if (c == EOF) {
        return -1;
    }
    *byte = (uint8_t)c;
    bytes_in++;
    return 1;
}

void hal_uart_write(const uint8_t *data, size_t len)
{
    if (tx) {
        fwrite(data, 1, len, tx);
    }
}

uint32_t hal_millis(void) { return bytes_in * 25u / 24u; }   /* 960 bytes/s at 9600 8N1 */

void hal_log(const char *line) { puts(line); }
