"""Per-frame stage latencies and their percentiles."""

from __future__ import annotations

import os
import time
from array import array
from collections import defaultdict
from contextlib import contextmanager

import numpy as np

# The pipeline's stages, in data-flow order. Offline, "total" is one frame's wall time in the main thread's
# loop, the wait for the reader included; "decode", "preprocess" and "model" run in the reader thread (one
# frame ahead), overlapping "refine", "filter" and "record". Live, "total" is the latency a user sees: from
# the frame's arrival to its pose's output (the model runs in the main thread then).
STAGES = ("decode", "preprocess", "model", "refine", "filter", "record", "total")


class StageTimer:
    """Collects one duration per stage per frame, in milliseconds."""

    def __init__(self):
        self.samples: dict[str, array] = defaultdict(lambda: array("d"))  # 8 bytes a sample, for long streams
        self.current: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, 1000 * (time.perf_counter() - t0))

    def add(self, name: str, ms: float) -> None:
        self.current[name] = ms
        self.samples[name].append(ms)

    def next_frame(self) -> dict[str, float]:
        """The finished frame's latencies; starts a new frame."""
        done, self.current = self.current, {}
        return done

    def percentiles(self) -> dict[str, dict[str, float]]:
        """{stage: {"p50": ms, "p95": ms, "p99": ms, "max": ms}} for every stage that ran, in STAGES order."""
        order = [s for s in STAGES if s in self.samples] + [s for s in self.samples if s not in STAGES]
        return {s: summarise(self.samples[s]) for s in order}


def summarise(samples) -> dict[str, float]:
    """p50 / p95 / p99 / max of a series (an average hides the frames a live camera loses)."""
    p50, p95, p99 = np.percentile(samples, [50, 95, 99])
    return {"p50": float(p50), "p95": float(p95), "p99": float(p99), "max": float(np.max(samples))}


def streaming_threads() -> int:
    """Torch threads for the per-frame model: all cores but one, which the decoding thread and Rerun's
    encoder need (on 2 cores, two model threads made the stream slower end to end: docs/benchmarks.md)."""
    return max(1, (os.cpu_count() or 2) - 1)
