"""The one set of checks every dataset reader applies where numbers enter reloc.

Each check raises a DatasetError whose message starts with ``where`` (the file and the frame), so a bad
pose is reported as such instead of surfacing later as an SVD failure, a NaN median or a camera at the
origin. Rotations must be orthonormal within ``ROTATION_TOLERANCE`` (max |R^T R - I|) with determinant +1.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from reloc.datasets.base import DatasetError, Frame, Intrinsics
from reloc.geometry import ROTATION_TOLERANCE, rotation_problem

__all__ = ["ROTATION_TOLERANCE", "check_camera_to_world", "check_frame", "check_intrinsics",
           "check_quaternion", "check_split_names"]


def check_finite(values: np.ndarray, what: str, where: str) -> None:
    if not np.all(np.isfinite(values)):
        raise DatasetError(f"{where}: the {what} has a NaN or infinite value")


def check_camera_to_world(T: np.ndarray, where: str) -> None:
    """A 4x4 (or 3x4) rigid transform: finite, a proper rotation, bottom row 0 0 0 1."""
    T = np.asarray(T, dtype=np.float64)
    check_finite(T, "pose matrix", where)
    if not np.any(T):  # what a failed export writes; it used to pass as the identity at the origin
        raise DatasetError(f"{where}: the pose matrix is all zeros")
    if T.shape == (4, 4) and not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=ROTATION_TOLERANCE):
        raise DatasetError(f"{where}: the pose matrix's last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    problem = rotation_problem(T[:3, :3])
    if problem:
        raise DatasetError(f"{where}: the pose's rotation is {problem}")


def check_quaternion(q: np.ndarray, where: str) -> None:
    """A rotation written as a quaternion: finite and of unit length within the tolerance."""
    q = np.asarray(q, dtype=np.float64)
    check_finite(q, "quaternion", where)
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > ROTATION_TOLERANCE:
        raise DatasetError(f"{where}: the quaternion has length {norm:.3g}, expected 1 (a rotation)")


def check_intrinsics(intr: Intrinsics, where: str) -> None:
    """Positive focal lengths and image size, the principal point inside the image."""
    values = np.array([intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height], dtype=np.float64)
    check_finite(values, "intrinsics", where)
    if min(intr.fx, intr.fy) <= 0 or min(intr.width, intr.height) <= 0:
        raise DatasetError(f"{where}: focal lengths and image size must be positive, got fx={intr.fx:g} "
                           f"fy={intr.fy:g} for {intr.width}x{intr.height}")
    if not (0 <= intr.cx <= intr.width and 0 <= intr.cy <= intr.height):
        raise DatasetError(f"{where}: principal point ({intr.cx:g}, {intr.cy:g}) is outside the "
                           f"{intr.width}x{intr.height} image")


def check_frame(frame: Frame, where: str) -> None:
    """What every reader yields, whatever it converted from: finite centre and rotation, valid intrinsics."""
    check_finite(frame.pose.position, "camera centre", where)
    check_finite(frame.pose.quaternion, "rotation", where)
    if frame.intrinsics is not None:
        check_intrinsics(frame.intrinsics, where)


def check_split_names(wanted: set[str] | None, found: Iterable[str], listing: str) -> None:
    """Every name a split lists must be a frame of the dataset: a typo must not shrink the split silently."""
    if wanted is None:
        return
    unmatched = sorted(wanted - set(found))
    if unmatched:
        shown = ", ".join(unmatched[:3]) + (f" (and {len(unmatched) - 3} more)" if len(unmatched) > 3 else "")
        raise DatasetError(f"{listing}: {len(unmatched)} split name(s) match no frame: {shown}")
