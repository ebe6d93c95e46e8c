#include "clampless/notify.h"

#include <stdarg.h>
#include <stdio.h>
#include <systemd/sd-daemon.h>

void cl_notify_ready(const char *status)
{
	sd_notifyf(0, "READY=1\nSTATUS=%s", status ? status : "running");
}

void cl_notify_status(const char *fmt, ...)
{
	char buf[256];
	va_list ap;
	va_start(ap, fmt);
	vsnprintf(buf, sizeof buf, fmt, ap);
	va_end(ap);
	sd_notifyf(0, "STATUS=%s", buf);
}

void cl_notify_stopping(void)
{
	sd_notify(0, "STOPPING=1");
}

void cl_notify_reloading(void)
{
	sd_notify(0, "RELOADING=1");
}

void cl_notify_watchdog(void)
{
	sd_notify(0, "WATCHDOG=1");
}

uint64_t cl_notify_watchdog_usec(void)
{
	uint64_t usec = 0;
	if (sd_watchdog_enabled(0, &usec) > 0)
		return usec;
	return 0;
}
