/* The three things the example firmware needs from a board. hal_host.c implements them on a PC;
 * on a controller they wrap the UART driver and a millisecond tick. */
#ifndef HAL_H
#define HAL_H

#include <stddef.h>
#include <stdint.h>

/* Returns 1 and sets *byte when a received byte is waiting, 0 when none is, -1 when the
 * stream has ended (host replay only). */
int hal_uart_read(uint8_t *byte);
void hal_uart_write(const uint8_t *data, size_t len);
uint32_t hal_millis(void);
void hal_log(const char *line);

/* Host build only (hal_host.c): open the replayed RX stream (NULL: stdin) and the TX file. */
int hal_host_open(const char *rx_path, const char *tx_path);
void hal_host_close(void);

/* The firmware's main loop; returns when the RX stream ends (host replay). */
int firmware_run(void);

#endif
