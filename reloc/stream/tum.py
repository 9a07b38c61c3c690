"""TUM trajectory files (``timestamp tx ty tz qx qy qz qw`` per line, camera-to-world), as evo reads them:
written by ``--trajectory``, read by ``--ground-truth`` to give a video its true poses."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from reloc.geometry import Pose, pose_from_tum, pose_to_tum
from reloc.outputs import write_text_atomic
from reloc.stream.sources import Source, SourceError, SourceFrame


def write_tum(path: str | Path, times: list[float], poses: list[Pose]) -> Path:
    lines = ["# timestamp tx ty tz qx qy qz qw (camera-to-world)"]
    lines += [f"{t:.6f} " + " ".join(f"{v:.7f}" for v in pose_to_tum(p)) for t, p in zip(times, poses, strict=True)]
    return write_text_atomic(path, "\n".join(lines) + "\n")


def read_tum(path: str | Path) -> tuple[np.ndarray, list[Pose]]:
    path = Path(path)
    if not path.is_file():
        raise SourceError(f"ground-truth trajectory not found: {path}")
    times, poses = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            values = [float(v) for v in line.replace(",", " ").split()]
        except ValueError:
            values = []
        if len(values) != 8:
            raise SourceError(f"{path}:{lineno}: expected 'timestamp tx ty tz qx qy qz qw', got {line.strip()!r}")
        try:
            poses.append(pose_from_tum(values[1:]))
        except ValueError as e:
            raise SourceError(f"{path}:{lineno}: {e}") from None
        times.append(values[0])
    if not poses:
        raise SourceError(f"{path}: no poses")
    return np.array(times), poses


class WithGroundTruth(Source):
    """Gives each frame of ``source`` the pose of the nearest timestamp within half a frame interval."""

    def __init__(self, source: Source, times: np.ndarray, poses: list[Pose]):
        self.source = source
        order = np.argsort(times)
        self.times, self.poses = np.asarray(times)[order], [poses[i] for i in order]
        self.tolerance = 0.5 / source.fps
        self.description, self.fps, self.intrinsics = source.description, source.fps, source.intrinsics
        self.length, self.has_truth = source.length, True

    def truth_at(self, t: float) -> Pose | None:
        i = int(np.clip(np.searchsorted(self.times, t), 1, len(self.times) - 1)) if len(self.times) > 1 else 0
        j = min((k for k in (i - 1, i) if 0 <= k < len(self.times)), key=lambda k: abs(self.times[k] - t))
        return self.poses[j] if abs(self.times[j] - t) <= self.tolerance else None

    def __iter__(self) -> Iterator[SourceFrame]:
        for frame in self.source:
            frame.truth = self.truth_at(frame.time_s)
            yield frame

    def decode_within(self, needs) -> None:
        self.source.decode_within(needs)

    def close(self) -> None:
        self.source.close()
