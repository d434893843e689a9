"""Online ICM (SPEC.md section 8): queries arrive one at a time.

online.py: the public Online object; replay.py: online_replay, OnlineResult, latency_stats;
state.py: Online.save / load; prepare.py: a map's one-time preparation (Online.prepare); window.py: the
device state of the window (kernels/window.cl); dense_side.py / descriptor_side.py: the
database factors from S_db / X_db; ranges.py: the normalisation ranges; kernels.py: keyword
launches and buffers; candidates.py: ``Online(..., candidates=K)``, SPEC 9 per arriving query
(host numpy; its float64 reference prcl/reference/online_candidates.py). The Plan (make_plan) lives in prcl.params beside Params."""
from ..params import Plan, make_plan
from .online import Online
from .prepare import MapPrep
from .replay import OnlineResult, latency_stats, online_replay

__all__ = ["Online", "OnlineResult", "online_replay", "make_plan", "latency_stats", "Plan",
           "MapPrep"]
