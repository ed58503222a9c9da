"""Evaluation of estimated trajectories against a reference (absolute, no alignment)."""

from fusionloc.evaluation.metrics import (
    RECALL_THRESHOLDS,
    evaluate,
    evaluate_fixes,
    match_frames,
    per_frame_errors,
    recall_label,
    relative_errors,
)

__all__ = ["RECALL_THRESHOLDS", "evaluate", "evaluate_fixes", "match_frames", "per_frame_errors", "recall_label",
           "relative_errors"]
