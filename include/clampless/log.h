/* Logging with levels to stderr. Under systemd (JOURNAL_STREAM set) each line carries the sd-daemon
 * "<N>" priority prefix so the journal keeps the level; on a terminal it carries the time and level name.
 * Never call it from the acquisition thread: it may block on a full pipe. Count there instead. */
#ifndef CLAMPLESS_LOG_H
#define CLAMPLESS_LOG_H

#ifdef __cplusplus
extern "C" {
#endif

/* Same numbers as syslog's priorities. */
enum cl_log_level { CL_LOG_ERR = 3, CL_LOG_WARN = 4, CL_LOG_NOTICE = 5, CL_LOG_INFO = 6, CL_LOG_DEBUG = 7 };

/* Messages above this level are dropped. Default CL_LOG_INFO, or $CLAMPLESS_LOG (error..debug). */
void cl_log_set_level(enum cl_log_level level);
enum cl_log_level cl_log_get_level(void);
/* "error", "warn", "notice", "info", "debug" -> level; -1 when unknown. */
int cl_log_level_parse(const char *name);

void cl_log(enum cl_log_level level, const char *fmt, ...) __attribute__((format(printf, 2, 3)));

#define cl_err(...) cl_log(CL_LOG_ERR, __VA_ARGS__)
#define cl_warn(...) cl_log(CL_LOG_WARN, __VA_ARGS__)
#define cl_notice(...) cl_log(CL_LOG_NOTICE, __VA_ARGS__)
#define cl_info(...) cl_log(CL_LOG_INFO, __VA_ARGS__)
#define cl_debug(...) cl_log(CL_LOG_DEBUG, __VA_ARGS__)

#ifdef __cplusplus
}
#endif
#endif
