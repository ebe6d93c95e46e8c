/* libFuzzer: the cell I/O client's decoding of Modbus replies (drivers/io_modbus.c): a status block (FC04,
 * CL_IR_COUNT input registers) as libmodbus hands it over, through decode_status (map magic and version, the
 * state/fault/result ranges, the flange pose: NaN, infinities, a quaternion off norm), and the register
 * helpers of clampless/cellmap.h on the same words. The statics are reached by including the driver. */
#include "../../drivers/io_modbus.c"
#include "fuzz_util.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
	fuzz_quiet();
	uint16_t r[CL_IR_COUNT];
	/* Registers arrive big-endian on the wire; fill the whole block (zero past the input's end). */
	for (size_t k = 0; k < CL_IR_COUNT; k++)
		r[k] = (uint16_t)((2 * k < size ? data[2 * k] << 8 : 0) | (2 * k + 1 < size ? data[2 * k + 1] : 0));
	/* A short input is mostly a block with the right header: keep the fuzzer past the magic check. */
	if (size < 4) {
		r[CL_IR_MAGIC] = CL_CELLMAP_MAGIC;
		r[CL_IR_VERSION] = CL_CELLMAP_VERSION;
	}
	struct cl_cell_status st;
	memset(&st, 0, sizeof st);
	char why[256];
	if (decode_status(r, &st, why, sizeof why) == 0) {
		/* What the client concludes from a decoded status must be a finite, rigid pose. */
		const double *R = st.T_W_T.r;
		double det = R[0] * (R[4] * R[8] - R[5] * R[7]) - R[1] * (R[3] * R[8] - R[5] * R[6]) +
			     R[2] * (R[3] * R[7] - R[4] * R[6]);
		if (!finite_tf(&st.T_W_T) || !(fabs(det - 1.0) < 1e-6))
			abort();
	}
	(void)cl_cellmap_get_f32(r);
	(void)cl_cellmap_get_u32(r);
	(void)cl_cellmap_state_name(r[1]);
	(void)cl_cellmap_fault_name((int16_t)r[2]);
	(void)cl_cellmap_result_name(r[3]);
	(void)cl_cellmap_cmd_name(r[4]);
	return 0;
}
