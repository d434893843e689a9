"""Evaluation: the authors' metrics (SPEC.md section 6) and plots."""
from . import metrics
# prcl.eval.ground_truth is the function (the module's names: from prcl.eval.ground_truth import ...)
from .ground_truth import frames_ground_truth, ground_truth, read_positions

__all__ = ["metrics", "ground_truth", "frames_ground_truth", "read_positions"]
