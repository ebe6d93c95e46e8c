/* The service manager's side channel (sd_notify, libsystemd): READY, STATUS lines, WATCHDOG pings, STOPPING.
 * Without $NOTIFY_SOCKET (not started by systemd) every call does nothing and succeeds. */
#ifndef CLAMPLESS_NOTIFY_H
#define CLAMPLESS_NOTIFY_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

void cl_notify_ready(const char *status);
void cl_notify_status(const char *fmt, ...) __attribute__((format(printf, 1, 2)));
void cl_notify_stopping(void);
void cl_notify_reloading(void);
void cl_notify_watchdog(void);
/* The watchdog period systemd asked for ($WATCHDOG_USEC), or 0 when none: ping at half of it. */
uint64_t cl_notify_watchdog_usec(void);

#ifdef __cplusplus
}
#endif
#endif
