"""The compile-time geometry of the candidate kernels (kernels/candidates.cl, candidates_pass.cl,
candlines.h): SeqConv's lines as distinct positions shared between slopes, and the #defines
(tables of offsets) that the streaming pass, the stepper and prcl.icm.indexed compile the
kernels with.
"""
from __future__ import annotations

import numpy as np

from ...seqlines import line_offsets

KERNEL_FILE = "candidates.cl"
#: The streaming pass's kernels (prcl_cand_topk, _seqconv, _lines, _square).
PASS_KERNEL_FILE = "candidates_pass.cl"



def line_positions(L: int, causal: bool):
    """SeqConv's lines as distinct positions: (pr, pc, pos, member) with position u at row
    offset pr[u] and column offset pc[u], sample t of slope s at position pos[s, t], and
    member[u, s] = 1 where position u lies on slope s's line."""
    dcol, drow = line_offsets(L, causal)
    index, pr, pc = {}, [], []
    pos = np.empty(drow.shape, dtype=np.int64)
    for s in range(drow.shape[0]):
        for t in range(dcol.shape[0]):
            key = (int(drow[s, t]), int(dcol[t]))
            if key not in index:
                index[key] = len(pr)
                pr.append(key[0])
                pc.append(key[1])
            pos[s, t] = index[key]
    member = np.zeros((len(pr), drow.shape[0]))
    for s in range(drow.shape[0]):
        member[pos[s], s] = 1.0
    return np.array(pr, dtype=np.int64), np.array(pc, dtype=np.int64), pos, member


def _table(a) -> str:
    return "{" + ",".join(str(int(v)) for v in np.ravel(a)) + "}"


def shared_lines(pos):
    """(core, rest): the positions on every slope's line, and for each distinct line (equal
    slopes merged) its other positions, padded with -1 to one length."""
    sets = []
    for row in pos:
        p = tuple(sorted(int(u) for u in row))
        if p not in sets:
            sets.append(p)
    core = sorted(set.intersection(*(set(p) for p in sets)))
    rest = [[u for u in p if u not in core] for p in sets]
    width = max(1, max(len(r) for r in rest))
    return core, [r + [-1] * (width - len(r)) for r in rest]


def line_defines(L: int, causal: bool) -> dict:
    pr, pc, pos, _ = line_positions(L, causal)
    core, rest = shared_lines(pos)
    assert core, "every line holds its node (d = 0, o = 0)"
    shared = {"PRCL_CAND_NCORE": len(core), "PRCL_CAND_CORE": _table(core),
              "PRCL_CAND_NSL": len(rest), "PRCL_CAND_NREST": len(rest[0]),
              "PRCL_CAND_REST": _table(rest)}
    return {"PRCL_CAND_U": len(pr), "PRCL_CAND_S": pos.shape[0], "PRCL_CAND_L": pos.shape[1],
            "PRCL_CAND_PR": _table(pr), "PRCL_CAND_PC": _table(pc), "PRCL_CAND_POS": _table(pos),
            "PRCL_CAND_RMIN": int(pr.min()), "PRCL_CAND_RMAX": int(pr.max()),
            "PRCL_CAND_CMIN": int(pc.min()), "PRCL_CAND_CMAX": int(pc.max()), **shared}
