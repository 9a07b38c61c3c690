"""Local features and matching: the one feature code path of the package (the map, map localisation, the
SIFT peer), and cosine retrieval over global features (the nearest-neighbour baseline, the filter's
confidence, the map's image retrieval).

Descriptors of every kind are stored as unit vectors, so one matcher serves all of them: the similarity
matrix of two sets is one matrix product. SIFT becomes RootSIFT (L1-normalised, square-rooted; Arandjelović
& Zisserman 2012), ORB's 256 bits become ±1/16 vectors whose dot product is 1 - 2·Hamming/256.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

FEATURE_KINDS = ("sift", "orb")


@dataclass
class LocalFeatures:
    xy: np.ndarray  # (N, 2) float32 pixel coordinates in the image they were detected in
    descriptors: np.ndarray  # (N, D) float32 unit rows

    def __len__(self) -> int:
        return len(self.xy)

    def subset(self, rows: np.ndarray) -> LocalFeatures:
        return LocalFeatures(self.xy[rows], self.descriptors[rows])


def grey(rgb: np.ndarray) -> np.ndarray:
    return rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


class FeatureExtractor:
    """``kind`` ('sift' or 'orb') capped at ``max_keypoints`` per image."""

    def __init__(self, kind: str = "sift", max_keypoints: int = 1024):
        if kind not in FEATURE_KINDS:
            raise ValueError(f"unknown local feature {kind!r}; expected one of {', '.join(FEATURE_KINDS)}")
        self.kind = kind
        self.max_keypoints = max_keypoints
        if kind == "sift":
            self._detector = cv2.SIFT_create(nfeatures=max_keypoints)
        else:
            self._detector = cv2.ORB_create(nfeatures=max_keypoints, fastThreshold=10)

    def __call__(self, rgb: np.ndarray) -> LocalFeatures:
        keypoints, desc = self._detector.detectAndCompute(grey(rgb), None)
        if desc is None or not keypoints:
            dim = 128 if self.kind == "sift" else 256
            return LocalFeatures(np.zeros((0, 2), np.float32), np.zeros((0, dim), np.float32))
        xy = np.array([k.pt for k in keypoints], dtype=np.float32)
        return LocalFeatures(xy, unit_descriptors(desc, self.kind))


def unit_descriptors(desc: np.ndarray, kind: str) -> np.ndarray:
    if kind == "sift":
        d = desc.astype(np.float32)
        d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
        return np.sqrt(d)  # RootSIFT: unit length in L2 by construction
    bits = np.unpackbits(desc, axis=1).astype(np.float32)
    return (2.0 * bits - 1.0) / np.sqrt(bits.shape[1])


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
    d_best = np.sqrt(np.maximum(2 - 2 * s_best, 0))
    d_second = np.sqrt(np.maximum(2 - 2 * s_second, 0))
    keep = mutual & (d_best < ratio * d_second)
    return np.stack([rows[keep], best[keep]], axis=1)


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
