#include "clampless/log.h"

#include <stdarg.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

static atomic_int level_now = -1;

static const char *const level_name[8] = {
	[CL_LOG_ERR] = "error", [CL_LOG_WARN] = "warn", [CL_LOG_NOTICE] = "notice",
	[CL_LOG_INFO] = "info", [CL_LOG_DEBUG] = "debug",
};

int cl_log_level_parse(const char *name)
{
	for (int i = CL_LOG_ERR; i <= CL_LOG_DEBUG; i++)
		if (name && strcmp(name, level_name[i]) == 0)
			return i;
	return -1;
}

void cl_log_set_level(enum cl_log_level level)
{
	atomic_store(&level_now, (int)level);
}

enum cl_log_level cl_log_get_level(void)
{
	int l = atomic_load(&level_now);
	if (l < 0) {
		l = cl_log_level_parse(getenv("CLAMPLESS_LOG"));
		if (l < 0)
			l = CL_LOG_INFO;
		atomic_store(&level_now, l);
	}
	return (enum cl_log_level)l;
}

void cl_log(enum cl_log_level level, const char *fmt, ...)
{
	if ((int)level > (int)cl_log_get_level())
		return;
	char line[1024];
	int n;
	/* One write per line, so lines from several threads never interleave. */
	if (getenv("JOURNAL_STREAM")) {
		n = snprintf(line, sizeof line, "<%d>", (int)level);
	} else {
		struct timespec ts;
		struct tm tm;
		clock_gettime(CLOCK_REALTIME, &ts);
		localtime_r(&ts.tv_sec, &tm);
		n = snprintf(line, sizeof line, "%02d:%02d:%02d.%03ld %-6s ", tm.tm_hour, tm.tm_min, tm.tm_sec,
			     ts.tv_nsec / 1000000, level_name[level & 7] ? level_name[level & 7] : "?");
	}
	va_list ap;
	va_start(ap, fmt);
	n += vsnprintf(line + n, sizeof line - (size_t)n - 1, fmt, ap);
	va_end(ap);
	if (n > (int)sizeof line - 2)
		n = (int)sizeof line - 2;
	line[n++] = '\n';
	fwrite(line, 1, (size_t)n, stderr);
}
