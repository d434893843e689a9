"""The methods of ``prcl compare``, each one function of a :class:`Dataset`: raw, SeqConv,
SeqSLAM (both trajectory searches), Delta, ABLE, OPR, VPR, MCN, ICM in the paper's
configuration and calibrated, prcl's defaults, and candidate ICM; ``METHODS`` names them for
``--methods`` (``parse_methods``), and a method a dataset cannot feed raises :class:`Skip`."""
from __future__ import annotations

from dataclasses import dataclass, field

import click
import numpy as np

import prcl
from prcl import baselines
from prcl.reference.candidates import DEFAULT_K


# ------------------------------------------------------------------------------ methods

@dataclass
class Dataset:
    name: str
    path: str
    S: np.ndarray
    GThard: np.ndarray
    GTsoft: np.ndarray | None = None
    S_db: np.ndarray | None = None
    S_q: np.ndarray | None = None
    D_db: np.ndarray | None = None
    D_q: np.ndarray | None = None
    labels: dict = field(default_factory=dict)

    @property
    def shape(self):
        return self.S.shape


class Skip(Exception):
    """This method cannot run on this dataset (the message says why)."""


def _raw(d, dev, progress):
    return d.S, {}


def _seqconv(d, dev, progress):
    return prcl.seqconv(d.S, device=dev), {}


def _seqslam(trajectory):
    def run(d, dev, progress):
        return baselines.seqslam(d.S, device=dev, trajectory=trajectory), {"trajectory": trajectory}
    return run


def _delta(d, dev, progress):
    """From the descriptors where the file has them (Delta's own input), else the dot products."""
    if d.D_db is not None and d.D_q is not None:
        return baselines.delta_descriptors(d.D_db, d.D_q, device=dev), {"from": "D_db, D_q"}
    if d.S_db is not None and d.S_q is not None:
        return baselines.delta(d.S, d.S_db, d.S_q, device=dev), {"from": "S, S_db, S_q"}
    raise Skip("needs S_db and S_q (dot products), or descriptors D_db and D_q")


def _able(d, dev, progress):
    return baselines.able(d.S, device=dev), {}


def _descriptors(d):
    if d.D_db is None or d.D_q is None:
        raise Skip("needs descriptors D_db and D_q")
    return d.D_db, d.D_q


def _opr(d, dev, progress):
    return baselines.opr(d.S), {}


def _vpr(d, dev, progress):
    return baselines.vpr(d.S, *_descriptors(d)), {}


def _mcn(d, dev, progress):
    return baselines.mcn(*_descriptors(d), seed=MCN_SEED), {"seed": MCN_SEED}


def _facts(r) -> dict:
    return {"iterations": r.iterations, "converged": r.converged, "w_seq": r.w_seq,
            "backoffs": r.backoffs}


def _icm(method, enhance=None, seq=True, calibrate="none"):
    """The paper's ICM (uncalibrated, dense), or its answers calibrated (SPEC 11)."""
    def run(d, dev, progress):
        r = prcl.optimize(d.S, d.S_db, d.S_q, method=method, enhance=enhance, seq=seq,
                          calibrate=calibrate, device=dev, progress=progress, preset="paper")
        return r.S, _facts(r)
    return run


def _defaults(d, dev, progress):
    """prcl.optimize with no option: the configuration chosen from the data (prcl/auto.py)."""
    r = prcl.optimize(d.S, d.S_db, d.S_q, device=dev, progress=progress)
    c = r.choice
    extra = {**_facts(r), "choice": (f"{c.method}, {'dense' if c.candidates is None else 'K=%d' % c.candidates}"
                                     f", {c.enhance or 'raw'}, calibrate {c.calibrate}")}
    return r if hasattr(r, "indptr") else r.S, extra


def _icm_cand(method, calibrate="none"):
    """Candidate ICM (SPEC 9) with K candidates per query; the result is a SparseResult, which
    prcl.metrics scores by SPEC 9's rule."""
    def run(d, dev, progress, K=DEFAULT_K):
        r = prcl.optimize(d.S, d.S_db, d.S_q, method=method, candidates=K, calibrate=calibrate,
                          device=dev, progress=progress, preset="paper")
        return r, {**_facts(r), "K": K, "nnz": r.nnz}
    return run


#: name -> (function(dataset, device, progress) -> (matrix, extra facts), one-line description)
METHODS = {
    "raw": (_raw, "the input S itself"),
    "seqconv": (_seqconv, "SeqConv: max over slopes 0.8..1.2 of the mean of S along L = 11 lines (SPEC 3)"),
    "seqslam": (_seqslam("openseqslam"), "SeqSLAM as OpenSeqSLAM: local contrast enhancement (R = 10), then "
                                          "its trajectory search (sum of DD along start-anchored lines, SPEC 7)"),
    "seqslam/centred": (_seqslam("centred"), "SeqSLAM with SeqConv's centred line search on -DD (prcl's variant)"),
    "delta": (_delta, "Delta descriptors (L = 16): cosine of the temporally differenced descriptors"),
    "able": (_able, "ABLE (= Diagonal): mean of norm(S) along the slope-1 diagonal over the last 11 frames"),
    "opr": (_opr, "OPR: lazy shortest-path search for one match per query on 1 / norm(S) (SPEC 10)"),
    "vpr": (_vpr, "VPR: OPR plus hash-vote relocalization on the descriptors (needs D_db, D_q)"),
    "mcn": (_mcn, "MCN: the minicolumn network on the descriptors, seed 0 (needs D_db, D_q)"),
    "icm-mul": (_icm("mul"), "ICM, mul exclusion, seq on, the paper's defaults"),
    "icm-min": (_icm("min"), "ICM, min exclusion, seq on, the paper's defaults"),
    "icm-mul+contrast": (_icm("mul", "contrast"), "ICM mul+seq on SeqSLAM's contrast-enhanced S"),
    "icm-min+contrast": (_icm("min", "contrast"), "ICM min+seq on SeqSLAM's contrast-enhanced S"),
    "icm-min/seqslam": (_icm("min", "seqslam", seq=False), "ICM min, seq off, on SeqSLAM's output"),
    "icm-mul/cal": (_icm("mul", calibrate="max"), "ICM mul+seq, each query's column divided by its max (SPEC 11)"),
    "icm-min/cal": (_icm("min", calibrate="max"), "ICM min+seq, each query's column divided by its max (SPEC 11)"),
    "defaults": (_defaults, "prcl.optimize with no option: method, candidates, enhancement and calibration chosen from the data"),
}
#: Candidate ICM (SPEC 9): named in --methods, or added by --candidates K; not in "all".
CANDIDATE_METHODS = {
    "icm-mul/cand": (_icm_cand("mul"), "candidate ICM mul (SPEC 9), K of --candidates per query"),
    "icm-min/cand": (_icm_cand("min"), "candidate ICM min (SPEC 9), K of --candidates per query"),
    "icm-mul/cand/cal": (_icm_cand("mul", "max"), "candidate ICM mul (SPEC 9), calibrated (SPEC 11)"),
    "icm-min/cand/cal": (_icm_cand("min", "max"), "candidate ICM min (SPEC 9), calibrated (SPEC 11)"),
}
#: Other names of methods: a column keeps the name asked for.
ALIASES = {"diagonal": "able"}
#: MCN is stochastic (SPEC 10): compare runs it with this seed.
MCN_SEED = 0


def parse_methods(ctx, param, value):
    """'raw,icm-min' (commas and/or spaces, case-insensitive; 'all') -> the method names."""
    if value is None or value.strip().lower() == "all":
        return list(METHODS)
    names = [n.strip().lower() for n in value.replace(",", " ").split()]
    if not names:
        raise click.BadParameter("no method given; choose from " + ", ".join(METHODS), ctx=ctx,
                                 param=param)
    for n in names:
        if n not in METHODS and n not in ALIASES and n not in CANDIDATE_METHODS:
            names_all = ", ".join([*METHODS, *CANDIDATE_METHODS])
            raise click.BadParameter(f"unknown method {n!r}; choose from {names_all} (or all)",
                                     ctx=ctx, param=param)
    return list(dict.fromkeys(names))
