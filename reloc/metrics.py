"""Error statistics reported by evaluate, run and robust (one definition of each number)."""

from __future__ import annotations

import numpy as np

# (position threshold in dataset units, rotation threshold in degrees)
THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (1.0, 10.0))


def threshold_key(pos: float, rot: float) -> str:
    return f"within_{pos:g}u_{rot:g}deg"


def error_summary(position_errors: np.ndarray, rotation_errors: np.ndarray) -> dict[str, float]:
    """Median / mean / 90th percentile of both errors and the fraction within each threshold.
    Infinite errors (failed queries) count as failures and push the statistics up honestly."""
    pos = np.asarray(position_errors, dtype=np.float64)
    rot = np.asarray(rotation_errors, dtype=np.float64)
    if pos.size == 0:
        raise ValueError("no errors to summarise")
    out = {
        "position_median": float(np.median(pos)),
        "rotation_median": float(np.median(rot)),
        "position_mean": float(np.mean(pos)),
        "rotation_mean": float(np.mean(rot)),
        "position_p90": float(np.percentile(pos, 90)),
        "rotation_p90": float(np.percentile(rot, 90)),
    }
    for tp, tr in THRESHOLDS:
        out[threshold_key(tp, tr)] = float(np.mean((pos <= tp) & (rot <= tr)))
    return out
