/* Cell configuration, in libconfig's format (config/NAME.conf), read with libconfig.
 *
 * Keys are dotted paths ("camera.exposure_us", "modbus.port"). A getter leaves the default when the key is
 * absent; a key that is present with the wrong type, out of range or NaN is an error whose message
 * (cl_err_msg) names the file, the line and the key: "config/sim.conf:12: camera.exposure_us: expected a
 * number in [10, 100000], got \"fast\"". */
#ifndef CLAMPLESS_CONFIG_H
#define CLAMPLESS_CONFIG_H

#include <stdbool.h>
#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct cl_config cl_config;

/* Parse a file. Syntax errors name file and line. */
int cl_config_load(const char *path, cl_config **out);
/* Parse text; `name` stands for the file name in messages. */
int cl_config_parse(const char *text, const char *name, cl_config **out);
void cl_config_destroy(cl_config *cfg);

/* The file the configuration came from (for resolving relative paths and for messages). */
const char *cl_config_name(const cl_config *cfg);
/* Resolve a path read from the file relative to the file's own folder (absolute paths unchanged). */
int cl_config_resolve_path(const cl_config *cfg, const char *rel, char *out, size_t out_size);

bool cl_config_has(const cl_config *cfg, const char *key);
/* An error naming the key when it is missing. */
int cl_config_require(const cl_config *cfg, const char *key);

int cl_config_int(const cl_config *cfg, const char *key, long long def, long long min, long long max,
		  long long *out);
int cl_config_double(const cl_config *cfg, const char *key, double def, double min, double max, double *out);
int cl_config_bool(const cl_config *cfg, const char *key, bool def, bool *out);
/* The string stays owned by cfg. */
int cl_config_string(const cl_config *cfg, const char *key, const char *def, const char **out);
/* One of `choices` (NULL-terminated); *out is its index. */
int cl_config_enum(const cl_config *cfg, const char *key, const char *const *choices, int def, int *out);
/* An array or list of exactly n numbers; absent leaves out unchanged and returns 0. */
int cl_config_doubles(const cl_config *cfg, const char *key, double *out, int n);

/* Override one setting from the command line: "modbus.port=1502", "camera.id=\"127.0.0.1\"" or
 * camera.id=127.0.0.1 (a value that is not a number or true/false is a string). An existing key keeps its
 * type (an error when the value does not fit it); a new key is created, with its groups. */
int cl_config_override(cl_config *cfg, const char *assignment);

/* Error on any member of group `section` ("" for the top level) not listed in `known` (NULL-terminated):
 * a misspelt key must not silently fall back to a default. */
int cl_config_check_keys(const cl_config *cfg, const char *section, const char *const *known);

#ifdef __cplusplus
}
#endif
#endif
