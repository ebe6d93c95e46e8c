/* The cycle journal: an append-only file of what the cell did, so nothing is lost and nothing is done twice.
 *
 * Format (docs/journal.md): one record a line, `<json object> #<crc32 of the json text, 8 hex digits>\n`. Every
 * record has "seq" (1, 2, ... over the file's life), "t" (UTC seconds, for people) and "type". Each append is
 * written whole with one write() and fsync'd before the call returns, so a record that is in the file happened.
 * A daemon killed mid-write leaves at most one torn last line: on open it is detected (no newline, bad CRC, bad
 * JSON), counted, logged and cut off, and appends continue after the last good record.
 *
 * Record types the daemon writes: cycle_begin {cycle, recipe, pallet}, scan {cycle, points, ...},
 * detections {cycle, list}, target {cycle, step, motion_seq, kind}, picked {cycle, step, ok},
 * placed {cycle, step, ok, ...}, skipped {cycle, step, why}, alarm {cycle, why}, cycle_end {cycle, outcome}. */
#ifndef CLAMPLESS_JOURNAL_H
#define CLAMPLESS_JOURNAL_H

#include <jansson.h>
#include <stdbool.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define CL_JOURNAL_MAX_STEPS 256

typedef struct cl_journal cl_journal;

/* What the journal says about the last cycle, read back on open. */
typedef struct cl_journal_state {
	uint64_t records;        /* good records in the file */
	uint64_t last_seq;       /* seq of the last good record (0: empty) */
	uint32_t torn;           /* torn or corrupt lines found and cut off */
	uint64_t last_cycle;     /* number of the last cycle begun (0: none) */
	bool cycle_open;         /* the last cycle has no cycle_end: the daemon stopped mid-cycle */
	char pallet[64];         /* that cycle's pallet id */
	uint32_t last_motion_seq; /* highest motion command sequence number ever sent */
	uint8_t placed[CL_JOURNAL_MAX_STEPS]; /* for the open cycle: step i placed (1) */
	uint8_t picked[CL_JOURNAL_MAX_STEPS]; /* for the open cycle: step i picked and not yet placed (1) */
	uint8_t done[CL_JOURNAL_MAX_STEPS];   /* for the open cycle: step i finished (placed or skipped) */
} cl_journal_state;

/* Open (creating) the journal at path, recover `state` from it (may be NULL). */
int cl_journal_open(const char *path, cl_journal **out, cl_journal_state *state);
void cl_journal_close(cl_journal *j);

/* Append a record of `type` with the members of `fields` (an object, may be NULL; not stolen). Returns the
 * record's seq (> 0) once it is on disk, or a negative error. */
int64_t cl_journal_append(cl_journal *j, const char *type, json_t *fields);

/* Read every good record of a journal file in order; `fn` returns nonzero to stop. Torn lines are skipped and
 * counted in *torn (may be NULL). Returns the number of records passed to fn, or a negative error. */
typedef int (*cl_journal_record_fn)(json_t *record, void *user);
int64_t cl_journal_read(const char *path, cl_journal_record_fn fn, void *user, uint32_t *torn);

/* Parse one journal line (without its newline); NULL when torn or corrupt. The caller owns the result. */
json_t *cl_journal_parse_line(const char *line, size_t len);

/* Fold one record into a recovery state (what cl_journal_open does for each record). */
void cl_journal_state_apply(cl_journal_state *s, json_t *record);

#ifdef __cplusplus
}
#endif
#endif
