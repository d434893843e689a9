"""Evaluation: the authors' metrics (SPEC.md section 6) and plots."""
from . import metrics

__all__ = ["metrics"]
