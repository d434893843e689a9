/* prcl: the distinct sample positions of SeqConv's lines as __constant tables (compiled with
 * prcl.icm.candidates.defines.line_defines), shared by kernels/candidates_pass.cl (the pass's
 * SeqConv and line sums) and kernels/candidates.cl (the line references and the update).
 * OpenCL C 1.2. */
#ifndef PRCL_CANDLINES_H
#define PRCL_CANDLINES_H
#ifdef PRCL_CAND_U
/* The distinct sample positions of SeqConv's lines (prcl.seqlines.line_offsets): position u is
 * (row offset PR[u], column offset PC[u]); sample t of slope s is position POS[s * L + t];
 * RMIN..RMAX, CMIN..CMAX the extremes of the offsets. */
__constant int prcl_cand_pr[PRCL_CAND_U] = PRCL_CAND_PR;
__constant int prcl_cand_pc[PRCL_CAND_U] = PRCL_CAND_PC;
__constant int prcl_cand_pos[PRCL_CAND_S * PRCL_CAND_L] = PRCL_CAND_POS;
#endif
#endif
