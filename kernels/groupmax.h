/* prcl: shared device code (#include "groupmax.h"): the work-group max of delta. */
/* Max-reduce a non-negative float over the work-group and fold it into *bits (atomic_max on
 * the bits of non-negative floats is the float maximum, independent of the order). */
inline void prcl_group_max(const float a, __local float *scratch, __global int *bits)
{
    const int lid = (int)(get_local_id(1) * get_local_size(0) + get_local_id(0));
    const int lsize = (int)(get_local_size(0) * get_local_size(1));
    scratch[lid] = a;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int step = lsize / 2; step > 0; step /= 2) {   /* lsize is a power of two */
        if (lid < step)
            scratch[lid] = fmax(scratch[lid], scratch[lid + step]);
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0)
        atomic_max(bits, as_int(scratch[0]));
}
