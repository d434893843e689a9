/* prcl: shared device code (#include "vector.h"): the PRCL_VEC column vectors of the
 * baseline kernels (contrast.cl, delta.cl). */
/* PRCL_VEC (-D, default 1): consecutive columns per work-item. CPUs: 8 (explicit vectors: PoCL's
 * work-item-loop vectorizer leaves kernels with runtime-length inner loops scalar); GPUs: 1
 * (neighbouring work-items read neighbouring memory). Blocks that reach past the last column take
 * the scalar path, one column at a time. */
#ifndef PRCL_VECTOR_H
#define PRCL_VECTOR_H
#ifndef PRCL_VEC
#define PRCL_VEC 1
#endif
#define PRCL_BL_CAT_(a, b) a##b
#define PRCL_BL_CAT(a, b) PRCL_BL_CAT_(a, b)
#if PRCL_VEC > 1
#define PRCL_BL_FV PRCL_BL_CAT(float, PRCL_VEC)
#define PRCL_BL_LOAD(p) PRCL_BL_CAT(vload, PRCL_VEC)(0, (p))
#define PRCL_BL_STORE(v, p) PRCL_BL_CAT(vstore, PRCL_VEC)((v), 0, (p))
#endif
#endif
