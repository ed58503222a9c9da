"""Evaluation of estimated trajectories against a reference (absolute, no alignment)."""

from fusionloc.evaluation.metrics import RECALL_THRESHOLDS, evaluate, match_frames, per_frame_errors, relative_errors

__all__ = ["RECALL_THRESHOLDS", "evaluate", "match_frames", "per_frame_errors", "relative_errors"]
