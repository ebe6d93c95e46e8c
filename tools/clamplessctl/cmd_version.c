#include "commands.h"

#include "clampless/version.h"

#include <stdio.h>
#include <string.h>

int cmd_version(int argc, char **argv)
{
	if (argc > 1 && (!strcmp(argv[1], "--help") || !strcmp(argv[1], "-h"))) {
		printf("usage: clamplessctl version\n  prints the version and the device backends built in\n");
		return 0;
	}
	printf("clamplessctl %s\nbackends: %s\n", CL_VERSION, cl_build_backends());
	return 0;
}
