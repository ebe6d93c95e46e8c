#include "clampless/version.h"

const char *cl_build_backends(void)
{
	return ""
#ifdef HAVE_ARAVIS
	       "aravis "
#endif
	       "v4l2 modbus socketcan";
}
