/* Host entry point of the example firmware: example_firmware [RX_FILE|-] [TX_FILE] */
#include <stdio.h>
#include <string.h>

#include "hal.h"

int main(int argc, char **argv)
{
    const char *rx = argc > 1 && strcmp(argv[1], "-") != 0 ? argv[1] : NULL;
    const char *tx = argc > 2 ? argv[2] : NULL;
    int rc;
    if (!hal_host_open(rx, tx)) {
        fprintf(stderr, "example_firmware: cannot open %s or %s\n", rx ? rx : "stdin",
                tx ? tx : "(no tx)");
        return 2;
    }
    rc = firmware_run();
    hal_host_close();
    return rc;
}
