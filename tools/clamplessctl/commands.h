/* clamplessctl's subcommands: one file each (cmd_<name>.c), listed in main.c's table.
 * Each returns the process exit status: 0 success, 1 failure, 2 bad usage. */
#ifndef CLAMPLESSCTL_COMMANDS_H
#define CLAMPLESSCTL_COMMANDS_H

int cmd_version(int argc, char **argv);
int cmd_match(int argc, char **argv);
int cmd_sample(int argc, char **argv);
int cmd_extract(int argc, char **argv);
int cmd_stripe(int argc, char **argv);
int cmd_calib(int argc, char **argv);
int cmd_render(int argc, char **argv);
int cmd_io(int argc, char **argv);
int cmd_status(int argc, char **argv);
int cmd_frame(int argc, char **argv);
int cmd_cloud(int argc, char **argv);
int cmd_view(int argc, char **argv);
int cmd_scan(int argc, char **argv);
int cmd_cellio(int argc, char **argv);
int cmd_mode(int argc, char **argv);
int cmd_reset(int argc, char **argv);
int cmd_log(int argc, char **argv);
int cmd_camera(int argc, char **argv);

#endif
