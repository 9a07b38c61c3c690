"""A dataset's lens: pinhole intrinsics plus OpenCV distortion, read from the dataset's own files
(nerfstudio's transforms.json, a COLMAP model's first camera).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from reloc.colmap import TO_OPENCV, load_pycolmap
from reloc.datasets.base import Dataset, DatasetError, Intrinsics
from reloc.datasets.readers import find_colmap_model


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
    """The training camera: the dataset's intrinsics and, for nerfstudio and COLMAP datasets (what
    ``reloc.label`` writes), their lens distortion."""
    if dataset.intrinsics is None:
        raise DatasetError(f"{dataset.root}: a map needs camera intrinsics and this dataset has none")
    distortion = np.zeros(4)
    if dataset.format == "nerfstudio":
        meta = json.loads((dataset.root / "transforms.json").read_text())
        distortion = np.array([float(meta.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2")])
    elif dataset.format == "colmap":
        distortion = colmap_distortion(dataset.root)
    return Camera(dataset.intrinsics, distortion)


def colmap_distortion(root: Path) -> np.ndarray:
    """The distortion of a COLMAP dataset's first camera (its datasets hold one camera per video)."""
    pycolmap = load_pycolmap()

    rec = pycolmap.Reconstruction(str(find_colmap_model(root)))
    camera = rec.cameras[min(rec.cameras)]
    to_opencv = TO_OPENCV.get(camera.model.name)
    if to_opencv is None:
        raise DatasetError(f"{root}: a map needs a lens of the pinhole family ({', '.join(TO_OPENCV)}); "
                       f"this dataset's camera is {camera.model.name}")
    return np.array(to_opencv(*camera.params)[4:8], dtype=float)
