"""Tracking against the map by projection: a frame's pose from the map images nearest to where the camera
is predicted to be, without detecting features in the frame.

The 3D points those map images observe are projected at the predicted pose; Lucas-Kanade starts each at
its projection and follows it from the map image that observed it into the frame (and back, to check),
and PnP from the prediction solves the pose on the points that hold. Like map localisation it is
drift-free (every point is a map point, every patch a map image's), at the cost of tracking: no SIFT
detection in the frame (50-80 ms a 480x270 frame on one core) and no descriptor matching. ORB-SLAM tracks
its local map the same way (projection, then a search in a small window), with a binary descriptor where
this follows the patch itself.
"""

from __future__ import annotations

from collections import OrderedDict

import cv2
import numpy as np

from reloc.datasets.lens import Camera
from reloc.geometry import pose_from_world_to_camera
from reloc.stream.local_features import lucas_kanade_both_ways
from reloc.stream.map_store import Map


class ProjectionTracker:
    """The pose of a frame from Lucas-Kanade between the nearest map images and the frame, seeded at the
    map points' projections at a predicted pose (see the module docstring)."""

    CACHE_IMAGES = 16  # decoded map images kept (a stream dwells near a few at a time)

    def __init__(self, the_map: Map, config):
        self.map = the_map
        self.config = config  # a RefineConfig
        self._cache: OrderedDict[tuple[int, tuple[int, int]], tuple[np.ndarray, np.ndarray]] = OrderedDict()

    def reference(self, i: int, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """(map image ``i`` resized to ``size`` (w, h), its observations' pixels there). A frame of another
        shape (a video resized without keeping its aspect) is the map's lens scaled per axis
        (``Intrinsics.scaled_to``): its map image is scaled the same way."""
        key = (i, size)
        if key not in self._cache:
            image = self.map.image(i)
            h, w = image.shape
            xy = self.map.keypoints[self.map.rows(i)] * np.array([size[0] / w, size[1] / h], np.float32)
            if (w, h) != size:
                image = cv2.resize(image, size, interpolation=cv2.INTER_AREA if w > size[0] else cv2.INTER_LINEAR)
            self._cache[key] = (image, xy)
            while len(self._cache) > self.CACHE_IMAGES:
                self._cache.popitem(last=False)
        self._cache.move_to_end(key)
        return self._cache[key]

    def follow(self, image: np.ndarray, camera: Camera, rvec: np.ndarray, tvec: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """(pixels in ``image``, their 3D points) of the nearest map images' points that Lucas-Kanade
        followed from their map image into ``image``: each map point from the nearest image that sees it,
        at most ``project_points`` of them, spread over the frame."""
        c = self.config
        size = (image.shape[1], image.shape[0])
        K, dist = camera.intrinsics.matrix(), camera.distortion
        R = cv2.Rodrigues(rvec)[0]
        nearest = self.map.cameras_near(pose_from_world_to_camera(R, np.ravel(tvec)), c.project_images,
                                        c.project_turn_deg)
        candidates, seen = [], np.zeros(len(self.map.points3D), bool)
        for i in nearest:
            ref = self.reference(i, size)
            points = self.map.point_index[self.map.rows(i)]
            xyz = self.map.points3D[points]
            in_front = (xyz @ R.T + np.ravel(tvec))[:, 2] > 0
            seeds = cv2.projectPoints(xyz, rvec, tvec, K, dist)[0].reshape(-1, 2)
            todo = in_front & ~seen[points] & np.all((seeds >= 0) & (seeds < size), axis=1)
            seen[points[todo]] = True
            if todo.any():
                candidates.append((ref[0], ref[1][todo], seeds[todo], points[todo]))
        if not candidates:
            return np.zeros((0, 2), np.float32), np.zeros((0, 3))
        chosen = spread(np.concatenate([seed for _, _, seed, _ in candidates]), c.project_points)
        found_xy, found_points, offset = [], [], 0
        for ref_image, start, seed, points in candidates:
            mine = chosen[(chosen >= offset) & (chosen < offset + len(seed))] - offset
            offset += len(seed)
            if len(mine) == 0:
                continue
            # a small window: the map image sees the patch from another viewpoint, and the larger the window
            # the more its perspective differs (demo: 21 px 0.019 u, 11 px 0.014 u, 7 px 0.011 u)
            moved, keep = lucas_kanade_both_ways(ref_image, image, start[mine], seed[mine], c.project_window,
                                                 c.klt_levels, c.fb_px)
            found_xy.append(moved[keep])
            found_points.append(points[mine][keep])
        return np.concatenate(found_xy), self.map.points3D[np.concatenate(found_points)]


SPREAD_CELL_PX = 24


def spread(xy: np.ndarray, n: int) -> np.ndarray:
    """Indices of at most ``n`` of the pixels ``xy``, spread over the image: one per grid cell, then a
    second per cell, and so on (PnP is better conditioned by points all over the frame than by a cluster);
    in input order within a round."""
    if len(xy) <= n:
        return np.arange(len(xy))
    column, row = (xy // SPREAD_CELL_PX).astype(np.int64).T
    cells = column * 100_000 + row
    order = np.argsort(cells, kind="stable")
    sorted_cells = cells[order]
    first_of_cell = np.r_[0, np.flatnonzero(np.diff(sorted_cells)) + 1]
    rank = np.arange(len(xy)) - np.repeat(first_of_cell, np.diff(np.r_[first_of_cell, len(xy)]))
    ranks = np.empty(len(xy), np.int64)
    ranks[order] = rank
    return np.sort(np.lexsort((np.arange(len(xy)), ranks))[:n])
