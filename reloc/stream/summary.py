"""The end-of-stream summary (stable JSON keys), its console form, and the atomic writing of output files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from reloc.geometry import Pose, pose_errors
from reloc.outputs import write_text_atomic
from reloc.stream.loop import FrameRecord, StreamResult
from reloc.stream.refine import SOURCES
from reloc.stream.timing import summarise

# Always present in the JSON summary (null where not applicable, e.g. errors without ground truth).
# "dropped": frames that could not be decoded; "frames_late_dropped": live, frames that arrived while an
# earlier one was processed; latency_ms.<stage>: p50 / p95 / p99 / max (live, "total" runs from a frame's
# arrival to its pose); map_fix_age_ms: how old the map answer under each refined pose was; map_failures:
# failed map localisations by cause (reloc.stream.refine.FAILURES).
SUMMARY_KEYS = ("frames", "dropped", "frames_late_dropped", "fps", "latency_ms", "map_fix_age_ms", "map_failures",
                "position_median_raw", "position_median_filtered", "rotation_median_raw",
                "rotation_median_filtered")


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


# The poses a frame record holds: PoseNet's (raw), PoseNet's through its own filter (posenet_filtered, with
# refinement on), the refiner's (refined), and the output (filtered: the fused one when refinement is on).
POSE_KINDS = ("raw", "posenet_filtered", "refined", "filtered")


def accuracy(records: list[FrameRecord]) -> dict[str, float | None]:
    """Median position / rotation errors and jitter of each pose kind (None where they do not apply)."""
    out: dict[str, float | None] = {}
    with_truth = [r for r in records if r.truth is not None]
    for kind in POSE_KINDS:
        rows = [r for r in with_truth if getattr(r, kind) is not None]
        pos, rot = pose_errors([getattr(r, kind) for r in rows], [r.truth for r in rows]) if rows else ([], [])
        segs = segments(rows)
        jitter = step_deviation([[getattr(r, kind) for r in s] for s in segs], [[r.truth for r in s] for s in segs])
        out[f"position_median_{kind}"] = _median(np.asarray(pos))
        out[f"rotation_median_{kind}"] = _median(np.asarray(rot))
        out[f"position_jitter_{kind}"] = _median(jitter)
    return out


def build_summary(result: StreamResult, source: str, model: str, units: str, filter_name: str,
                  recording: Path | None = None, trajectory: Path | None = None, refine: str = "none",
                  live: bool = False) -> dict:
    n = len(result.records)
    statuses = [r.filter_status for r in result.records]
    sources = [r.source for r in result.records]
    return {
        "frames": n,
        "dropped": len(result.dropped),
        "frames_late_dropped": len(result.late_dropped),
        "live": live,
        "fps": n / result.wall_s if result.wall_s > 0 else 0.0,
        "latency_ms": result.timer.percentiles(),
        "map_fix_age_ms": summarise(result.map_fix_age_ms) if result.map_fix_age_ms else None,
        "map_failures": result.map_failures,  # failed map localisations by cause (refine.FAILURES)
        **accuracy(result.records),
        "units": units,
        "filter": filter_name,
        "filter_damped": sum(s in ("damped", "partial") for s in statuses),  # frames with a damped measurement
        "refine": refine,
        "source_share": {k: sources.count(k) / n for k in SOURCES} if n else {},
        "wall_s": result.wall_s,
        "interrupted": result.interrupted,
        "source": source,
        "model": model,
        "recording": None if recording is None else str(recording),
        "trajectory": None if trajectory is None else str(trajectory),
        "warnings": result.dropped,
    }


def format_summary(s: dict) -> str:
    live = f", {s['frames_late_dropped']} dropped for arriving late (live)" if s.get("live") else ""
    lines = [f"{s['frames']} frames, {s['dropped']} dropped{live}, {s['fps']:.1f} frames/s"
             + (" (interrupted)" if s["interrupted"] else "")]
    stages = s["latency_ms"]
    if stages:
        lines.append("latency ms (p50 / p95): " + ", ".join(
            f"{k} {v['p50']:.1f} / {v['p95']:.1f}" for k, v in stages.items()))
        total = stages.get("total")
        if total:
            lines.append(f"{'arrival to pose' if s.get('live') else 'per frame'} ms: p50 {total['p50']:.1f}, "
                         f"p95 {total['p95']:.1f}, p99 {total['p99']:.1f}, max {total['max']:.1f}")
    if s.get("map_fix_age_ms"):
        a = s["map_fix_age_ms"]
        lines.append(f"age of the map answer under a refined pose ms: p50 {a['p50']:.0f}, p95 {a['p95']:.0f}, "
                     f"max {a['max']:.0f}")
    if s["position_median_raw"] is not None:
        u = s["units"]
        labels = {"raw": "PoseNet raw", "posenet_filtered": "PoseNet filtered", "refined": "refined", "filtered":
                  "fused (output)" if s.get("refine", "none") != "none" else "filtered"}
        for kind, label in labels.items():
            if s.get(f"position_median_{kind}") is not None:
                lines.append(f"median error {label + ':':17s} {s[f'position_median_{kind}']:.3f} {u}, "
                             f"{s[f'rotation_median_{kind}']:.2f}°, jitter {s[f'position_jitter_{kind}'] or 0:.3f} {u}")
    if s.get("refine", "none") != "none":
        lines.append("pose sources: " + ", ".join(f"{k} {v:.0%}" for k, v in s["source_share"].items()))
        if s.get("map_failures"):
            lines.append("map localisation failed: " + ", ".join(f"{k} {n}" for k, n in s["map_failures"].items()))
    return "\n".join(lines)


def write_summary(path: str | Path, summary: dict) -> Path:
    return write_text_atomic(path, json.dumps(summary, indent=1) + "\n")
