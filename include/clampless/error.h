/* Error codes and the last error's text.
 *
 * Every fallible call returns 0 (or a count) on success and a negative code on failure: -errno for system
 * errors, or one of the CL_E* codes below. The call also leaves a one-line message for the calling thread
 * that names what went wrong and where (file, line, key, field), readable with cl_err_msg() until the next
 * failing call on that thread. Setting it never allocates, so it is safe on the acquisition path. */
#ifndef CLAMPLESS_ERROR_H
#define CLAMPLESS_ERROR_H

#ifdef __cplusplus
extern "C" {
#endif

/* Domain errors start past the errno range, the way libmodbus keeps MODBUS_ENOBASE. */
enum {
	CL_ENOBASE = 100000,
	CL_EINVAL = CL_ENOBASE + 1, /* bad argument */
	CL_EFORMAT,                 /* malformed file or message */
	CL_ERANGE,                  /* value out of its allowed range */
	CL_ENOTFOUND,               /* missing key, model, device */
	CL_ETIMEOUT,                /* peer did not answer in time */
	CL_EPROTO,                  /* peer broke the protocol */
	CL_EIO,                     /* device or link failure */
	CL_EFULL,                   /* buffer full, item dropped */
	CL_EEMPTY,                  /* nothing to take */
	CL_EUNSUPPORTED,            /* not supported by this backend or build */
	CL_EREFUSED,                /* a safety check refused the request */
	CL_ESTATE,                  /* not allowed in the current state */
	CL_ELAST
};

/* Text for a code: strerror() for -errno, our own for CL_E*. Never NULL. */
const char *cl_strerror(int code);

/* Record the calling thread's last error message (printf format) and return -code unchanged, so callers
 * can write `return cl_errorf(-CL_EFORMAT, "%s:%d: ...", path, line);`. */
int cl_errorf(int code, const char *fmt, ...) __attribute__((format(printf, 2, 3)));

/* The calling thread's last error message; "" when none. Valid until the next cl_errorf on this thread. */
const char *cl_err_msg(void);

#ifdef __cplusplus
}
#endif
#endif
