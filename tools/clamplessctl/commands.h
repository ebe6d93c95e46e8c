/* clamplessctl's subcommands: one file each (cmd_<name>.c), listed in main.c's table.
 * Each returns the process exit status: 0 success, 1 failure, 2 bad usage. */
#ifndef CLAMPLESSCTL_COMMANDS_H
#define CLAMPLESSCTL_COMMANDS_H

int cmd_version(int argc, char **argv);
int cmd_sample(int argc, char **argv);
int cmd_extract(int argc, char **argv);
int cmd_stripe(int argc, char **argv);
int cmd_calib(int argc, char **argv);
int cmd_render(int argc, char **argv);
int cmd_io(int argc, char **argv);

#endif
