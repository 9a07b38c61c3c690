"""pycolmap, loaded the one way reloc needs it, and the conversions at its boundary (COLMAP camera models
to OpenCV's, registered images to :class:`reloc.geometry.Pose`). Labelling, the dataset readers and the
stream's map all take pycolmap from here.
"""

from __future__ import annotations

import os
import sys

import numpy as np

from reloc.geometry import Pose, pose_from_world_to_camera

# a COLMAP pinhole-family camera's parameters -> OPENCV's (fx, fy, cx, cy, k1, k2, p1, p2)
TO_OPENCV = {
    "SIMPLE_PINHOLE": lambda f, cx, cy: [f, f, cx, cy, 0, 0, 0, 0],
    "PINHOLE": lambda fx, fy, cx, cy: [fx, fy, cx, cy, 0, 0, 0, 0],
    "SIMPLE_RADIAL": lambda f, cx, cy, k: [f, f, cx, cy, k, 0, 0, 0],
    "RADIAL": lambda f, cx, cy, k1, k2: [f, f, cx, cy, k1, k2, 0, 0],
    "OPENCV": lambda *params: list(params),
}


def load_pycolmap():
    """pycolmap, loaded the one way reloc needs it loaded (every module gets it from here)."""
    # OpenCV must be loaded before pycolmap: pycolmap's wheel carries its own zlib, and when it is loaded
    # first, cv2.imwrite of a PNG aborts the process (double free in deflateEnd; pycolmap 4.2.1).
    import cv2  # noqa: F401

    if "pycolmap" not in sys.modules:
        # pycolmap brings its own OpenMP runtime, which reads OMP_NUM_THREADS once, when it is loaded.
        # Left at every core, the code inside it that uses OpenMP (faiss, OpenBLAS) splits work as threads
        # come free, so its sums depend on the schedule. One OpenMP thread there; COLMAP's own thread
        # pools still use SfmOptions.threads, and torch keeps its own runtime.
        previous = os.environ.get("OMP_NUM_THREADS")
        os.environ["OMP_NUM_THREADS"] = "1"
        try:
            import pycolmap  # noqa: F401
        finally:
            if previous is None:
                del os.environ["OMP_NUM_THREADS"]
            else:
                os.environ["OMP_NUM_THREADS"] = previous
    return sys.modules["pycolmap"]


def set_colmap_logging(verbose: bool) -> None:
    """COLMAP logs every image at INFO level and Ceres warns of every rejected solver step; keep errors
    only unless ``verbose`` (the report says what registered and why the rest did not)."""
    pycolmap = load_pycolmap()
    pycolmap.logging.minloglevel = pycolmap.logging.INFO if verbose else pycolmap.logging.ERROR


def reset_random_state(seed: int) -> None:
    """Seed COLMAP's process-wide random generator (and C's rand). The options' own seeds do not reach
    every draw, so every stage that draws from it reseeds it first: its result then depends on its inputs
    alone, not on what ran before it in the process (without it, a second label() call gave another
    model, and each COLMAP vocabulary built in one process differed from the one before it)."""
    load_pycolmap().set_random_seed(seed)


def camera_pose(image) -> Pose:
    """A registered pycolmap image -> camera-to-world Pose (OpenCV axes, like COLMAP's)."""
    m = image.cam_from_world().matrix()
    return pose_from_world_to_camera(m[:, :3], m[:, 3])


def observed_point_ids(image) -> np.ndarray:
    """Per keypoint of a registered image, the id of the 3D point it observes (-1: none)."""
    return np.array([p.point3D_id if p.has_point3D() else -1 for p in image.points2D], dtype=np.int64)


def camera_poses(rec) -> dict[str, Pose]:
    """Name -> Pose of every registered image of a reconstruction."""
    return {im.name: camera_pose(im) for im in rec.images.values() if im.has_pose}


def reconstruction_stats(rec) -> dict:
    return {
        "registered_images": rec.num_reg_images(),
        "points3D": rec.num_points3D(),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "mean_track_length": float(rec.compute_mean_track_length()),
    }
