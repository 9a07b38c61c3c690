"""pycolmap wrappers for labelling, one module a stage (as hloc's): every function takes explicit options
and a thread count so that ``reloc.label`` stays in control of the CPU; all state lives in one COLMAP
database file; poses leave as :class:`reloc.geometry.Pose`.

    images ──extract.extract_features──► database (keypoints, descriptors, one camera per sequence)
           ──pairs.sequential_pairs──► match.match_pairs ──► verified two-view geometries of neighbours
           ──retrieval.retrieval_pairs──► loop closures, pairs between a second video and the first, by
               a bag of the scene's own visual words (no download) ──► match.match_pairs
           ──mapping.reconstruct──► largest pycolmap.Reconstruction (global mapping)
           ──mapping.register_missing / register_images──► the same model with more images

Known-pose triangulation and localisation against a map (the stream's) are ``reloc.map`` and
``reloc.refine``, on OpenCV features.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from reloc.geometry import Pose, pose_from_world_to_camera

# a COLMAP pinhole-family camera's parameters -> OPENCV's (fx, fy, cx, cy, k1, k2, p1, p2)
TO_OPENCV = {
    "SIMPLE_PINHOLE": lambda f, cx, cy: [f, f, cx, cy, 0, 0, 0, 0],
    "PINHOLE": lambda fx, fy, cx, cy: [fx, fy, cx, cy, 0, 0, 0, 0],
    "SIMPLE_RADIAL": lambda f, cx, cy, k: [f, f, cx, cy, k, 0, 0, 0],
    "RADIAL": lambda f, cx, cy, k1, k2: [f, f, cx, cy, k1, k2, 0, 0],
    "OPENCV": lambda *params: list(params),
}


class SfmError(RuntimeError):
    """Structure from motion could not produce a usable model; the message says why."""


@dataclass
class SfmOptions:
    # One thread by default: with two, features and matching ran 1.5-2x faster but under a loaded CPU the
    # same input gave poses ~1e-3 units apart (the suite's small walk, docs/experiments.md); labelling
    # must give the same dataset twice. --threads 2 trades that for speed.
    threads: int = 1
    max_image_size: int = 1600  # SIFT runs on images downscaled to this longest side
    max_num_features: int = 8192
    # SIFT's default DoG threshold (0.0067) keeps too few low-contrast near-field features at video
    # resolution; with only far-field matches the translations are unobservable and models break up
    # (rooftop, 480x270: default -> broken model; 0.002 -> correct up to ~1.4 % of the extent).
    peak_threshold: float = 0.002
    camera_model: str = "SIMPLE_RADIAL"  # f, cx, cy, k: enough for phone and action cameras at low res
    camera_params: str = ""  # known intrinsics, e.g. "419,240,135,0" (comma separated, camera_model order)
    overlap: int = 10  # each frame is matched with the next `overlap` frames of its sequence
    quadratic_overlap: bool = True  # ...and with the frames 2, 4, 8, ... 2^overlap further on
    loop_period: int = 5  # every loop_period-th frame looks for loop closures by retrieval...
    loop_candidates: int = 10  # ...and is matched with this many most similar far-away frames
    vocabulary_words: int = 1024  # size of the scene's own visual vocabulary
    min_num_matches: int = 15  # verified inliers for a pair to count
    reregister_min_inliers: int = 15  # PnP inliers to re-register a frame next to registered ones
    seed: int = 0  # fixes RANSAC and the mapper's choices, so reruns give the same model


def chunks(items: Sequence, size: int) -> Iterable[Sequence]:
    for i in range(0, len(items), size):
        yield items[i:i + size]


def _pycolmap():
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
    pycolmap = _pycolmap()
    pycolmap.logging.minloglevel = pycolmap.logging.INFO if verbose else pycolmap.logging.ERROR


def reset_random_state(seed: int) -> None:
    """Seed COLMAP's process-wide random generator (and C's rand). The options' own seeds do not reach
    every draw, so every stage that draws from it reseeds it first: its result then depends on its inputs
    alone, not on what ran before it in the process (without it, a second label() call gave another
    model, and each COLMAP vocabulary built in one process differed from the one before it)."""
    _pycolmap().set_random_seed(seed)


def camera_pose(image) -> Pose:
    """A registered pycolmap image -> camera-to-world Pose (OpenCV axes, like COLMAP's)."""
    m = image.cam_from_world().matrix()
    return pose_from_world_to_camera(m[:, :3], m[:, 3])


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
