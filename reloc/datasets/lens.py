"""A dataset's lens as the map and the corruptions use it: pinhole intrinsics plus OpenCV distortion
(both read with the dataset, ``reloc.datasets.readers``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from reloc.colmap import TO_OPENCV
from reloc.datasets.base import Dataset, DatasetError, Intrinsics


@dataclass
class Camera:
    """Pinhole intrinsics plus OpenCV distortion (k1, k2, p1, p2[, k3]) at the map's image size."""

    intrinsics: Intrinsics
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(4))

    def at_size(self, width: int, height: int) -> Camera:
        """The same lens at another image size (distortion is in normalised coordinates: unchanged)."""
        return Camera(self.intrinsics.scaled_to(width, height), self.distortion)

    def normalised(self, xy: np.ndarray) -> np.ndarray:
        """Undistorted normalised image coordinates (x/z, y/z) of pixel positions."""
        if len(xy) == 0:
            return np.zeros((0, 2))
        pts = cv2.undistortPoints(np.asarray(xy, np.float64).reshape(-1, 1, 2), self.intrinsics.matrix(),
                                  self.distortion)
        return pts.reshape(-1, 2)


def dataset_camera(dataset: Dataset) -> Camera:
    """The training camera: the dataset's intrinsics and lens distortion (read with the dataset)."""
    if dataset.intrinsics is None:
        raise DatasetError(f"{dataset.root}: a map needs camera intrinsics and this dataset has none")
    if dataset.distortion is None:
        raise DatasetError(f"{dataset.root}: a map needs a lens of the pinhole family ({', '.join(TO_OPENCV)}); "
                           f"this dataset's camera is {dataset.lens}")
    return Camera(dataset.intrinsics, dataset.distortion)
