/* Version and build features. */
#ifndef CLAMPLESS_VERSION_H
#define CLAMPLESS_VERSION_H

#ifdef __cplusplus
extern "C" {
#endif

#define CL_VERSION "0.1.0"

/* Space-separated names of the device backends compiled into this build ("aravis v4l2 modbus ..."). */
const char *cl_build_backends(void);

#ifdef __cplusplus
}
#endif
#endif
