"""The end-of-stream summary (stable JSON keys), its console form, and the TUM trajectory file."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from reloc.geometry import Pose, pose_errors
from reloc.stream.loop import FrameRecord, StreamResult

# Always present in the JSON summary (null where not applicable, e.g. errors without ground truth).
SUMMARY_KEYS = ("frames", "dropped", "fps", "latency_ms", "position_median_raw", "position_median_filtered",
                "rotation_median_raw", "rotation_median_filtered")


def segments(records: list[FrameRecord]) -> list[list[FrameRecord]]:
    """Consecutive runs of frames without a gap."""
    runs: list[list[FrameRecord]] = []
    for r in records:
        if r.new_segment or not runs:
            runs.append([])
        runs[-1].append(r)
    return runs


def step_deviation(predicted: list[list[Pose]], truth: list[list[Pose]]) -> np.ndarray:
    """Frame-to-frame jitter: for each pair of consecutive frames of a segment, the distance between the
    predicted step and the true step, ||(p̂[t+1] - p̂[t]) - (p[t+1] - p[t])||."""
    out = []
    for pred, true in zip(predicted, truth, strict=True):
        p = np.array([x.position for x in pred])
        t = np.array([x.position for x in true])
        if len(p) > 1:
            out.append(np.linalg.norm(np.diff(p, axis=0) - np.diff(t, axis=0), axis=1))
    return np.concatenate(out) if out else np.zeros(0)


def _median(a: np.ndarray) -> float | None:
    return float(np.median(a)) if len(a) else None


def accuracy(records: list[FrameRecord]) -> dict[str, float | None]:
    """Median position / rotation errors and jitter, raw and filtered (None where they do not apply)."""
    out: dict[str, float | None] = {}
    with_truth = [r for r in records if r.truth is not None]
    for kind in ("raw", "filtered"):
        rows = [r for r in with_truth if (r.raw if kind == "raw" else r.filtered) is not None]
        pick = (lambda r: r.raw) if kind == "raw" else (lambda r: r.filtered)
        pos, rot = pose_errors([pick(r) for r in rows], [r.truth for r in rows]) if rows else ([], [])
        segs = [s for s in segments(rows)]
        jitter = step_deviation([[pick(r) for r in s] for s in segs], [[r.truth for r in s] for s in segs])
        out[f"position_median_{kind}"] = _median(np.asarray(pos))
        out[f"rotation_median_{kind}"] = _median(np.asarray(rot))
        out[f"position_jitter_{kind}"] = _median(jitter)
    return out


def build_summary(result: StreamResult, source: str, model: str, units: str, filter_name: str,
                  recording: Path | None = None, trajectory: Path | None = None) -> dict:
    n = len(result.records)
    statuses = [r.filter_status for r in result.records]
    return {
        "frames": n,
        "dropped": len(result.dropped),
        "fps": n / result.wall_s if result.wall_s > 0 else 0.0,
        "latency_ms": result.timer.percentiles(),
        **accuracy(result.records),
        "units": units,
        "filter": filter_name,
        "filter_damped": sum(s in ("damped", "partial") for s in statuses),  # frames with a damped measurement
        "wall_s": result.wall_s,
        "interrupted": result.interrupted,
        "source": source,
        "model": model,
        "recording": None if recording is None else str(recording),
        "trajectory": None if trajectory is None else str(trajectory),
        "warnings": result.dropped,
    }


def format_summary(s: dict) -> str:
    lines = [f"{s['frames']} frames, {s['dropped']} dropped, {s['fps']:.1f} frames/s"
             + (" (interrupted)" if s["interrupted"] else "")]
    stages = s["latency_ms"]
    if stages:
        lines.append("latency ms (p50 / p95): " + ", ".join(
            f"{k} {v['p50']:.1f} / {v['p95']:.1f}" for k, v in stages.items()))
    if s["position_median_raw"] is not None:
        u = s["units"]
        lines.append(f"median error raw:      {s['position_median_raw']:.3f} {u}, {s['rotation_median_raw']:.2f}°, "
                     f"jitter {s['position_jitter_raw'] or 0:.3f} {u}")
        if s["position_median_filtered"] is not None:
            lines.append(f"median error filtered: {s['position_median_filtered']:.3f} {u}, "
                         f"{s['rotation_median_filtered']:.2f}°, jitter {s['position_jitter_filtered'] or 0:.3f} {u}")
    return "\n".join(lines)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write to a temporary file and rename: an interrupted run never leaves a half-written output."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(tmp, 0o644)  # mkstemp makes it private; an output file is not
    os.replace(tmp, path)
    return path


def write_summary(path: str | Path, summary: dict) -> Path:
    return write_text_atomic(path, json.dumps(summary, indent=1) + "\n")
