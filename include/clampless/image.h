/* 8-bit mono images and their files (PGM, PNG), read and written with OpenCV.
 *
 * Rows are stored top first, row v at data + v * stride; stride >= width. The loader accepts only 8-bit,
 * single-channel images: a 16-bit or colour file, a truncated or non-image file is an error whose message
 * names the file and what is wrong ("scan.png: 16-bit image; an 8-bit mono image is expected"). */
#ifndef CLAMPLESS_IMAGE_H
#define CLAMPLESS_IMAGE_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct cl_image {
	uint32_t width, height;
	size_t stride; /* bytes from one row's start to the next */
	uint8_t *data; /* owned by the image (cl_image_init / cl_image_load; freed by cl_image_finish) */
} cl_image;

/* Allocate a zeroed width x height image, rows padded to 64 bytes. 0, -CL_EINVAL (zero size), -ENOMEM. */
int cl_image_init(cl_image *img, uint32_t width, uint32_t height);
/* Free the pixels; the struct is left zeroed. NULL and a zeroed image are no-ops. */
void cl_image_finish(cl_image *img);

/* Read a PGM (P5, P2) or PNG file into a new image (*img need not be initialised; on error it is zeroed).
 * Errors: -ENOENT (and other -errno) when the file cannot be read; -CL_EFORMAT when it is not a PGM or PNG,
 * is truncated or corrupt; -CL_EUNSUPPORTED for a 16-bit or colour image. */
int cl_image_load(const char *path, cl_image *img);

/* Write by the name's extension: ".pgm" (binary P5) or ".png". -CL_EINVAL for another extension or a bad
 * image, -CL_EIO when the write fails. */
int cl_image_save(const char *path, const cl_image *img);

#ifdef __cplusplus
}
#endif
#endif
