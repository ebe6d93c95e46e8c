#include "clampless/error.h"

#include <stdarg.h>
#include <stdio.h>
#include <string.h>

static _Thread_local char last_msg[512];

static const char *const domain_text[] = {
	[CL_EINVAL - CL_ENOBASE] = "invalid argument",
	[CL_EFORMAT - CL_ENOBASE] = "malformed input",
	[CL_ERANGE - CL_ENOBASE] = "value out of range",
	[CL_ENOTFOUND - CL_ENOBASE] = "not found",
	[CL_ETIMEOUT - CL_ENOBASE] = "timed out",
	[CL_EPROTO - CL_ENOBASE] = "protocol error",
	[CL_EIO - CL_ENOBASE] = "device or link failure",
	[CL_EFULL - CL_ENOBASE] = "buffer full",
	[CL_EEMPTY - CL_ENOBASE] = "empty",
	[CL_EUNSUPPORTED - CL_ENOBASE] = "not supported",
	[CL_EREFUSED - CL_ENOBASE] = "refused by a safety check",
	[CL_ESTATE - CL_ENOBASE] = "not allowed in this state",
};

const char *cl_strerror(int code)
{
	int c = code < 0 ? -code : code;
	if (c > CL_ENOBASE && c < CL_ELAST && domain_text[c - CL_ENOBASE])
		return domain_text[c - CL_ENOBASE];
	if (c > 0 && c < CL_ENOBASE)
		return strerror(c);
	return c == 0 ? "success" : "unknown error";
}

int cl_errorf(int code, const char *fmt, ...)
{
	va_list ap;
	va_start(ap, fmt);
	vsnprintf(last_msg, sizeof last_msg, fmt, ap);
	va_end(ap);
	return code;
}

const char *cl_err_msg(void)
{
	return last_msg;
}
