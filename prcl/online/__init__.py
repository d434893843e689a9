"""Online ICM (SPEC.md section 8): queries arrive one at a time."""
from .stream import Online, OnlineResult, latency_stats, make_plan, online_replay

__all__ = ["Online", "OnlineResult", "online_replay", "make_plan", "latency_stats"]
