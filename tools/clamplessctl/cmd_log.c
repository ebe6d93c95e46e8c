/* clamplessctl log: the journal's last cycles, from the daemon or straight from the journal file. */
#include "commands.h"
#include "daemon_client.h"

#include "clampless/ctl.h"
#include "clampless/error.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

static void usage(FILE *f)
{
	fprintf(f, "usage: clamplessctl log [--cycles N] [--journal FILE] [--json] [--socket PATH]\n"
		   "  the records of the journal's last N cycles (default 3): cycle_begin, scan, detections, targets,\n"
		   "  picked, placed, skipped, alarms, cycle_end, and manual actions, one a line\n"
		   "  --cycles N      how many cycles back (1..1000)\n"
		   "  --journal FILE  read the journal file itself (works with the daemon stopped)\n"
		   "  --json          the records as a JSON array\n" DC_OPTS_HELP
		   "exit status: 0 ok, 1 failure, 2 usage, 3 daemon not reachable\n");
}

static void print_record(json_t *rec)
{
	json_t *seq = json_object_get(rec, "seq"), *t = json_object_get(rec, "t"), *type = json_object_get(rec, "type");
	char when[32] = "?";
	if (json_is_number(t)) {
		time_t s = (time_t)json_number_value(t);
		struct tm tm;
		gmtime_r(&s, &tm);
		strftime(when, sizeof when, "%Y-%m-%d %H:%M:%S", &tm);
	}
	json_t *rest = json_deep_copy(rec);
	json_object_del(rest, "seq");
	json_object_del(rest, "t");
	json_object_del(rest, "type");
	char *s = json_dumps(rest, JSON_COMPACT | JSON_PRESERVE_ORDER | JSON_REAL_PRECISION(6));
	printf("%6lld %s %-12s %s\n", (long long)json_integer_value(seq), when, json_string_value(type) ? json_string_value(type) : "?",
	       s ? s : "");
	free(s);
	json_decref(rest);
}

int cmd_log(int argc, char **argv)
{
	struct dc_opts o;
	dc_opts_init(&o, 5000);
	const char *journal = NULL;
	long cycles = 3;
	for (int i = 1; i < argc; i++) {
		if (!strcmp(argv[i], "--help") || !strcmp(argv[i], "-h")) {
			usage(stdout);
			return EXIT_OK;
		}
		int t = dc_opt(&o, "log", argc, argv, &i);
		if (t < 0)
			return EXIT_USAGE;
		if (t)
			continue;
		if ((!strcmp(argv[i], "--cycles") || !strcmp(argv[i], "--journal")) && i + 1 < argc) {
			if (!strcmp(argv[i], "--journal")) {
				journal = argv[++i];
				continue;
			}
			char *end;
			cycles = strtol(argv[++i], &end, 10);
			if (*end || cycles < 1 || cycles > 1000) {
				fprintf(stderr, "clamplessctl log: --cycles '%s': expected 1..1000\n", argv[i]);
				return EXIT_USAGE;
			}
			continue;
		}
		fprintf(stderr, "clamplessctl log: unexpected argument '%s'%s\n", argv[i],
			!strncmp(argv[i], "--", 2) ? " (or its value is missing)" : "");
		usage(stderr);
		return EXIT_USAGE;
	}
	json_t *recs;
	uint32_t torn = 0;
	const char *source;
	json_t *r = NULL;
	if (journal) {
		recs = cl_ctl_journal_tail(journal, (int)cycles, &torn);
		if (!recs) {
			fprintf(stderr, "clamplessctl log: %s\n", cl_err_msg());
			return EXIT_FAIL;
		}
		source = journal;
	} else {
		int rc = dc_request(&o, "log", "log", json_pack("{s:i}", "cycles", (int)cycles), &r, NULL, NULL);
		if (rc != EXIT_OK)
			return rc;
		recs = json_incref(json_object_get(r, "records"));
		torn = (uint32_t)json_integer_value(json_object_get(r, "torn"));
		source = json_string_value(json_object_get(r, "journal"));
	}
	if (o.json) {
		dc_print_json(recs);
	} else {
		printf("journal %s: %zu records of the last %ld cycles%s\n", source ? source : "?", json_array_size(recs), cycles,
		       torn ? " (torn lines skipped)" : "");
		size_t i;
		json_t *x;
		json_array_foreach(recs, i, x) print_record(x);
	}
	json_decref(recs);
	json_decref(r);
	return EXIT_OK;
}
