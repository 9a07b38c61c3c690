"""Local features and matching: the one feature code path of the package (the map, map localisation, the
SIFT peer), cosine retrieval over global features (the nearest-neighbour baseline, the filter's
confidence, the map's image retrieval), and the forward-backward Lucas-Kanade both trackers follow points
with.

SIFT (OpenCV), chosen by measurement over ORB (docs/experiments.md), is stored as RootSIFT (L1-normalised,
square-rooted; Arandjelović & Zisserman 2012): unit vectors, so the similarity matrix of two sets is one
matrix product and the ratio test works on it directly.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree


@dataclass
class LocalFeatures:
    xy: np.ndarray  # (N, 2) float32 pixel coordinates in the image they were detected in
    descriptors: np.ndarray  # (N, D) float32 unit rows

    def __len__(self) -> int:
        return len(self.xy)


def grey(rgb: np.ndarray) -> np.ndarray:
    return rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


OPENCV_CONTRAST_THRESHOLD = 0.04  # OpenCV's default, and what maps without a stored threshold were built with


class LocalFeatureExtractor:
    """SIFT keypoints (at most ``max_keypoints``, the strongest by response) and their RootSIFT descriptors.
    A low ``contrast_threshold`` adapts to the scene by itself: a textured image still keeps its strongest
    ``max_keypoints`` (the weak extra candidates are cut by response), a low-contrast one keeps keypoints
    the default threshold would have dropped."""

    def __init__(self, max_keypoints: int = 1024, contrast_threshold: float = OPENCV_CONTRAST_THRESHOLD):
        self._sift = cv2.SIFT_create(nfeatures=max_keypoints, contrastThreshold=contrast_threshold)

    def __call__(self, rgb: np.ndarray) -> LocalFeatures:
        keypoints, desc = self._sift.detectAndCompute(grey(rgb), None)
        if desc is None or not keypoints:
            return LocalFeatures(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32))
        return LocalFeatures(np.array([k.pt for k in keypoints], dtype=np.float32), root_sift(desc))


def root_sift(desc: np.ndarray) -> np.ndarray:
    d = desc.astype(np.float32)
    d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(d)  # unit length in L2 by construction


def unit_distance(similarity: np.ndarray) -> np.ndarray:
    """The Euclidean distance of unit vectors from their dot product."""
    return np.sqrt(np.maximum(2 - 2 * similarity, 0))


def match(a: np.ndarray, b: np.ndarray, ratio: float = 0.85) -> np.ndarray:
    """(M, 2) index pairs (row of ``a``, row of ``b``): mutual nearest neighbours that pass Lowe's ratio
    test on the descriptor distance."""
    if len(a) == 0 or len(b) < 2:
        return np.zeros((0, 2), np.int64)
    sim = a @ b.T
    rows = np.arange(len(a))
    best = sim.argmax(axis=1)
    s_best = sim[rows, best]
    mutual = np.ascontiguousarray(sim.T).argmax(axis=1)[best] == rows  # column argmax, cache-friendly
    sim[rows, best] = -np.inf
    s_second = sim.max(axis=1)
    d_best, d_second = unit_distance(s_best), unit_distance(s_second)
    keep = mutual & (d_best < ratio * d_second)
    return np.stack([rows[keep], best[keep]], axis=1)


def match_near(projected: np.ndarray, descriptors: np.ndarray, query: LocalFeatures, radius_px: float,
               ratio: float = 0.9) -> np.ndarray:
    """Search by projection: for each row (a map point's projection ``projected[r]`` and its descriptor),
    the most similar query keypoint within ``radius_px``, kept when it is ``ratio`` times closer than the
    next one there. A window holds few candidates, so look-alikes elsewhere in the image do not compete
    (as they do in :func:`match`). (M, 2) pairs (row, query keypoint), one row per keypoint (the most
    similar), most similar first."""
    if len(query) == 0 or len(projected) == 0:
        return np.zeros((0, 2), np.int64)
    k = min(4, len(query))
    distance, near = cKDTree(query.xy).query(projected, k=k, distance_upper_bound=radius_px)
    distance, near = distance.reshape(len(projected), k), near.reshape(len(projected), k)
    found = np.isfinite(distance)
    near = np.where(found, near, 0)  # the tree marks "none" with len(query)
    sim = np.einsum("rd,rkd->rk", descriptors, query.descriptors[near])
    desc = np.where(found, unit_distance(sim), np.inf)
    order = np.argsort(desc, axis=1)
    best = np.take_along_axis(desc, order[:, :1], 1)[:, 0]
    second = np.take_along_axis(desc, order[:, 1:2], 1)[:, 0] if k > 1 else np.full(len(projected), np.inf)
    keep = np.flatnonzero(np.isfinite(best) & (best < ratio * second))
    pairs = np.c_[keep, np.take_along_axis(near, order[:, :1], 1)[keep, 0]]
    pairs = pairs[np.argsort(best[keep], kind="stable")]
    return pairs[np.sort(np.unique(pairs[:, 1], return_index=True)[1])]


def unit_rows(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def nearest_by_cosine(query: np.ndarray, database: np.ndarray, k: int = 1) -> np.ndarray:
    """Indices of the ``k`` database rows most similar (cosine) to each query row, best first:
    (k,) for one query vector, (Q, k) for a matrix of queries."""
    sim = unit_rows(query) @ unit_rows(database).T
    k = min(k, sim.shape[-1])
    top = np.argpartition(-sim, k - 1, axis=-1)[..., :k]
    order = np.argsort(-np.take_along_axis(sim, top, axis=-1), axis=-1, kind="stable")
    return np.take_along_axis(top, order, axis=-1)


def lucas_kanade_both_ways(prev: np.ndarray, image: np.ndarray, points: np.ndarray, seeds: np.ndarray | None,
                           window: int, levels: int, max_back_px: float) -> tuple[np.ndarray, np.ndarray]:
    """(where pyramidal Lucas-Kanade followed ``points`` (N, 2) of ``prev`` into ``image``, which of them
    held): each started at its seed (else where it was), then followed back, started where it came from;
    a point holds when both ways converged and the way back ends within ``max_back_px`` of it."""
    lk = {"winSize": (window, window), "maxLevel": levels,
          "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)}
    start = np.ascontiguousarray(points, np.float32).reshape(-1, 1, 2)
    if seeds is None:
        moved, ok, _ = cv2.calcOpticalFlowPyrLK(prev, image, start, None, **lk)
        back, ok_back, _ = cv2.calcOpticalFlowPyrLK(image, prev, moved, None, **lk)
    else:  # both ways from the seeds: the way back is as long as the way there
        flow = cv2.OPTFLOW_USE_INITIAL_FLOW
        seeded = np.ascontiguousarray(seeds, np.float32).reshape(-1, 1, 2)
        moved, ok, _ = cv2.calcOpticalFlowPyrLK(prev, image, start, seeded, flags=flow, **lk)
        back, ok_back, _ = cv2.calcOpticalFlowPyrLK(image, prev, moved, start.copy(), flags=flow, **lk)
    error = np.linalg.norm((back - start).reshape(-1, 2), axis=1)
    return moved.reshape(-1, 2), (ok.ravel() == 1) & (ok_back.ravel() == 1) & (error < max_back_px)
