#include "clampless/journal.h"

#include "clampless/error.h"
#include "clampless/log.h"

#include <errno.h>
#include <fcntl.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <time.h>
#include <unistd.h>
#include <zlib.h>

struct cl_journal {
	int fd;
	uint64_t seq;
	char path[512];
};

#define MAX_LINE (1u << 20)

json_t *cl_journal_parse_line(const char *line, size_t len)
{
	/* "<json> #xxxxxxxx" */
	if (len < 12 || line[len - 10] != ' ' || line[len - 9] != '#')
		return NULL;
	size_t jlen = len - 10;
	char hex[9];
	memcpy(hex, line + len - 8, 8);
	hex[8] = 0;
	char *end;
	unsigned long want = strtoul(hex, &end, 16);
	if (*end)
		return NULL;
	unsigned long got = crc32(0L, (const Bytef *)line, (uInt)jlen);
	if (got != want)
		return NULL;
	json_t *rec = json_loadb(line, jlen, 0, NULL);
	if (!json_is_object(rec) || !json_is_integer(json_object_get(rec, "seq")) ||
	    !json_is_string(json_object_get(rec, "type"))) {
		json_decref(rec);
		return NULL;
	}
	return rec;
}

static int step_of(json_t *rec)
{
	json_t *s = json_object_get(rec, "step");
	if (!json_is_integer(s))
		return -1;
	json_int_t v = json_integer_value(s);
	return (v >= 0 && v < CL_JOURNAL_MAX_STEPS) ? (int)v : -1;
}

void cl_journal_state_apply(cl_journal_state *s, json_t *rec)
{
	const char *type = json_string_value(json_object_get(rec, "type"));
	s->records++;
	s->last_seq = (uint64_t)json_integer_value(json_object_get(rec, "seq"));
	json_t *ms = json_object_get(rec, "motion_seq");
	if (json_is_integer(ms) && (uint32_t)json_integer_value(ms) > s->last_motion_seq)
		s->last_motion_seq = (uint32_t)json_integer_value(ms);
	if (!type)
		return;
	int step = step_of(rec);
	if (!strcmp(type, "cycle_begin")) {
		s->last_cycle = (uint64_t)json_integer_value(json_object_get(rec, "cycle"));
		s->cycle_open = true;
		const char *p = json_string_value(json_object_get(rec, "pallet"));
		snprintf(s->pallet, sizeof s->pallet, "%s", p ? p : "");
		memset(s->placed, 0, sizeof s->placed);
		memset(s->picked, 0, sizeof s->picked);
		memset(s->done, 0, sizeof s->done);
	} else if (!strcmp(type, "cycle_end")) {
		s->cycle_open = false;
	} else if (!strcmp(type, "picked") && step >= 0) {
		s->picked[step] = json_is_true(json_object_get(rec, "ok"));
	} else if (!strcmp(type, "placed") && step >= 0) {
		if (json_is_true(json_object_get(rec, "ok")))
			s->placed[step] = 1;
		s->picked[step] = 0;
		s->done[step] = 1;
	} else if (!strcmp(type, "skipped") && step >= 0) {
		s->done[step] = 1;
		s->picked[step] = 0;
	}
}

/* Calls fn for each good line; *good_end is the offset just past the last good line. */
static int64_t scan_fd(int fd, const char *path, cl_journal_record_fn fn, void *user, uint32_t *torn, off_t *good_end)
{
	FILE *f = fdopen(dup(fd), "rb");
	if (!f)
		return cl_errorf(-errno, "%s: %s", path, strerror(errno));
	char *line = NULL;
	size_t cap = 0;
	ssize_t n;
	int64_t count = 0;
	off_t pos = 0;
	*good_end = 0;
	uint32_t bad = 0;
	bool stop = false;
	while (!stop && (n = getline(&line, &cap, f)) > 0) {
		pos += n;
		json_t *rec = NULL;
		if (line[n - 1] == '\n' && (size_t)n <= MAX_LINE)
			rec = cl_journal_parse_line(line, (size_t)n - 1);
		if (!rec) {
			bad++;
			continue;
		}
		count++;
		*good_end = pos;
		if (fn && fn(rec, user))
			stop = true;
		json_decref(rec);
	}
	free(line);
	fclose(f);
	if (torn)
		*torn = bad;
	return count;
}

static int apply_fn(json_t *rec, void *user)
{
	cl_journal_state_apply(user, rec);
	return 0;
}

int cl_journal_open(const char *path, cl_journal **out, cl_journal_state *state)
{
	if (!path || !out)
		return cl_errorf(-CL_EINVAL, "journal: no path given");
	*out = NULL;
	cl_journal_state local;
	cl_journal_state *s = state ? state : &local;
	memset(s, 0, sizeof *s);
	int fd = open(path, O_RDWR | O_CREAT | O_CLOEXEC, 0640);
	if (fd < 0)
		return cl_errorf(-errno, "%s: cannot open journal: %s", path, strerror(errno));
	off_t good_end = 0;
	int64_t n = scan_fd(fd, path, apply_fn, s, &s->torn, &good_end);
	if (n < 0) {
		close(fd);
		return (int)n;
	}
	struct stat st;
	if (fstat(fd, &st) == 0 && st.st_size != good_end) {
		/* Bad lines after the last good one are a torn write: cut them so appends start clean. Bad lines in
		 * the middle (a disk fault) stay in the file for a person to look at; reading skips them. */
		cl_warn("%s: %u torn or corrupt record(s) ignored; cutting %lld trailing bytes", path, s->torn,
			(long long)(st.st_size - good_end));
		if (ftruncate(fd, good_end) < 0 || fsync(fd) < 0) {
			int e = errno;
			close(fd);
			return cl_errorf(-e, "%s: cannot cut torn record: %s", path, strerror(e));
		}
	} else if (s->torn) {
		cl_warn("%s: %u corrupt record(s) in the middle of the journal ignored", path, s->torn);
	}
	if (lseek(fd, 0, SEEK_END) < 0) {
		int e = errno;
		close(fd);
		return cl_errorf(-e, "%s: %s", path, strerror(e));
	}
	cl_journal *j = calloc(1, sizeof *j);
	if (!j) {
		close(fd);
		return cl_errorf(-ENOMEM, "journal: out of memory");
	}
	j->fd = fd;
	j->seq = s->last_seq;
	snprintf(j->path, sizeof j->path, "%s", path);
	*out = j;
	return 0;
}

void cl_journal_close(cl_journal *j)
{
	if (!j)
		return;
	close(j->fd);
	free(j);
}

int64_t cl_journal_append(cl_journal *j, const char *type, json_t *fields)
{
	if (!j || !type || (fields && !json_is_object(fields)))
		return cl_errorf(-CL_EINVAL, "journal: bad append arguments");
	json_t *rec = json_object();
	if (!rec)
		return cl_errorf(-ENOMEM, "journal: out of memory");
	struct timespec ts;
	clock_gettime(CLOCK_REALTIME, &ts);
	json_object_set_new(rec, "seq", json_integer((json_int_t)(j->seq + 1)));
	json_object_set_new(rec, "t", json_real((double)ts.tv_sec + ts.tv_nsec * 1e-9));
	json_object_set_new(rec, "type", json_string(type));
	if (fields)
		json_object_update(rec, fields);
	char *text = json_dumps(rec, JSON_COMPACT | JSON_ENSURE_ASCII | JSON_REAL_PRECISION(12));
	json_decref(rec);
	if (!text)
		return cl_errorf(-ENOMEM, "journal: cannot encode record");
	size_t len = strlen(text);
	if (len + 11 > MAX_LINE) {
		free(text);
		return cl_errorf(-CL_ERANGE, "%s: record of %zu bytes is too large", j->path, len);
	}
	char *line = malloc(len + 12);
	if (!line) {
		free(text);
		return cl_errorf(-ENOMEM, "journal: out of memory");
	}
	memcpy(line, text, len);
	snprintf(line + len, 12, " #%08lx\n", crc32(0L, (const Bytef *)text, (uInt)len));
	free(text);
	size_t total = len + 11, done = 0;
	int rc = 0;
	off_t start = lseek(j->fd, 0, SEEK_END);
	while (done < total) {
		ssize_t w = write(j->fd, line + done, total - done);
		if (w < 0 && errno == EINTR)
			continue;
		if (w <= 0) {
			rc = cl_errorf(-(w < 0 ? errno : EIO), "%s: journal write failed: %s", j->path,
				       strerror(w < 0 ? errno : EIO));
			break;
		}
		done += (size_t)w;
	}
	free(line);
	/* A half-written line would swallow the next record when read back: take it out again. */
	if (rc < 0 && start >= 0 && ftruncate(j->fd, start) == 0)
		lseek(j->fd, 0, SEEK_END);
	if (rc == 0 && fdatasync(j->fd) < 0)
		rc = cl_errorf(-errno, "%s: journal fsync failed: %s", j->path, strerror(errno));
	if (rc < 0)
		return rc;
	return (int64_t)++j->seq;
}

int64_t cl_journal_read(const char *path, cl_journal_record_fn fn, void *user, uint32_t *torn)
{
	if (!path)
		return cl_errorf(-CL_EINVAL, "journal: no path given");
	int fd = open(path, O_RDONLY | O_CLOEXEC);
	if (fd < 0)
		return cl_errorf(-errno, "%s: cannot open journal: %s", path, strerror(errno));
	off_t good_end = 0;
	int64_t n = scan_fd(fd, path, fn, user, torn, &good_end);
	close(fd);
	return n;
}
