/* libFuzzer: the journal reader (clampless/journal.h): every line through cl_journal_parse_line and into a
 * recovery state (cl_journal_state_apply), then the whole input as a journal file read by cl_journal_read and
 * recovered by cl_journal_open (which cuts a torn tail off, as on a restart after a kill). */
#include "clampless/journal.h"
#include "fuzz_util.h"

static int count(json_t *rec, void *user)
{
	(void)rec;
	(*(int64_t *)user)++;
	return 0;
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
	fuzz_quiet();
	cl_journal_state s;
	memset(&s, 0, sizeof s);
	size_t i = 0;
	while (i < size) {
		const uint8_t *nl = memchr(data + i, '\n', size - i);
		size_t n = nl ? (size_t)(nl - (data + i)) : size - i;
		char *line = malloc(n ? n : 1); /* exact size: a read past the line is caught */
		if (!line)
			abort();
		memcpy(line, data + i, n);
		json_t *rec = cl_journal_parse_line(line, n);
		if (rec) {
			cl_journal_state_apply(&s, rec);
			json_decref(rec);
		}
		free(line);
		i += n + 1;
	}
	const char *path = fuzz_file(data, size, ".journal");
	int64_t seen = 0;
	uint32_t torn = 0;
	int64_t got = cl_journal_read(path, count, &seen, &torn);
	if (got >= 0 && got != seen)
		abort();
	cl_journal *j = NULL;
	cl_journal_state st;
	if (cl_journal_open(path, &j, &st) == 0) {
		/* Recovery keeps exactly the records the reader accepts. */
		if (got >= 0 && st.records != (uint64_t)got)
			abort();
		cl_journal_close(j);
	}
	return 0;
}
