"""What every dataset reader yields: frames with an image path, a Pose and (when known) intrinsics."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from reloc.errors import RelocError
from reloc.geometry import Pose


class DatasetError(RelocError):
    """A dataset folder or file that cannot be read; the message names the file (and line)."""


class MissingSplitError(DatasetError):
    """The dataset does not define the split asked for (as opposed to defining it wrongly)."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels for an image of ``width`` x ``height``."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def scaled_to(self, width: int, height: int) -> Intrinsics:
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, width, height)

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("fx", "fy", "cx", "cy", "width", "height")}

    @classmethod
    def from_dict(cls, d: dict) -> Intrinsics:
        return cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
                   int(d["width"]), int(d["height"]))


@dataclass(frozen=True)
class Frame:
    image_path: Path
    pose: Pose
    name: str  # stable id within the dataset, e.g. "seq-01/frame-000000"
    intrinsics: Intrinsics | None = None
    distortion: np.ndarray | None = None  # this image's own OpenCV (k1, k2, p1, p2), where cameras differ


@dataclass
class Dataset:
    root: Path
    format: str
    split: str
    frames: list[Frame] = field(default_factory=list)
    units: str = "units"
    # The lens beyond the intrinsics: OpenCV distortion (k1, k2, p1, p2), as the dataset's own files give
    # it (nerfstudio's transforms.json, a COLMAP model's first camera); None for a lens outside OpenCV's
    # pinhole family, which ``lens`` then names.
    distortion: np.ndarray | None = field(default_factory=lambda: np.zeros(4))
    lens: str = "PINHOLE"

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def positions(self) -> np.ndarray:
        return np.array([f.pose.position for f in self.frames]).reshape(-1, 3)

    @property
    def quaternions(self) -> np.ndarray:
        return np.array([f.pose.quaternion for f in self.frames]).reshape(-1, 4)

    @property
    def intrinsics(self) -> Intrinsics | None:
        """The intrinsics shared by the frames, if any frame has them."""
        return next((f.intrinsics for f in self.frames if f.intrinsics is not None), None)


def require_file(path: Path, what: str, error: type[DatasetError] = DatasetError) -> Path:
    if not path.is_file():
        raise error(f"{what} not found: {path}")
    return path


def check_images_exist(frames: list[Frame], listing: Path) -> None:
    missing = [f.image_path for f in frames if not f.image_path.is_file()]
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise DatasetError(f"{listing}: image not found: {missing[0]}{more}")


def parse_floats(text: str, count: int, where: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in text.split()])
    except ValueError:
        raise DatasetError(f"{where}: expected {count} numbers, got {text.strip()!r}") from None
    if values.size != count:
        raise DatasetError(f"{where}: expected {count} numbers, got {values.size}")
    return values
