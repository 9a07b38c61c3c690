"""Tracking against the map by projection: a frame's pose from the map images nearest to where the camera
is predicted to be, without detecting features in the frame.

The 3D points those map images observe are projected at the predicted pose; Lucas-Kanade starts each at
its projection and follows it from the map image that observed it into the frame (and back, to check),
and PnP from the prediction solves the pose on the points that hold. Like map localisation it is
drift-free (every point is a map point, every patch a map image's), at the cost of tracking: no SIFT
detection in the frame (50-80 ms a 480x270 frame on one core) and no descriptor matching. ORB-SLAM tracks
its local map the same way (projection, then a search in a small window), with a binary descriptor where
this follows the patch itself.

Without a predicted pose (map localisation: a new segment, or a step longer than projection reaches), the
points start where a homography from ORB matches between each map image and the frame carries them
(:meth:`ProjectionTracker.follow_matched`): a first pose, from which projection gives the pose. It
replaces SIFT on most frames that need a map localisation (``Refiner.seeded``).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from reloc.datasets.lens import Camera
from reloc.geometry import pose_from_world_to_camera
from reloc.stream.local_features import lucas_kanade_both_ways
from reloc.stream.map_store import Map


class MapView:
    """A map image at a frame's size: grey pixels, its observations' pixels, its ORB features (on demand)."""

    def __init__(self, image: np.ndarray, xy: np.ndarray):
        self.image, self.xy = image, xy

    @cached_property
    def orb(self) -> Features:
        return orb_features(self.image)


class ProjectionTracker:
    """The pose of a frame from Lucas-Kanade between the nearest map images and the frame, seeded at the
    map points' projections at a predicted pose (see the module docstring)."""

    CACHE_IMAGES = 16  # decoded map images kept (a stream dwells near a few at a time)

    def __init__(self, the_map: Map, config):
        self.map = the_map
        self.config = config  # a RefineConfig
        self._cache: OrderedDict[tuple[int, tuple[int, int]], MapView] = OrderedDict()

    def view(self, i: int, size: tuple[int, int]) -> MapView:
        """Map image ``i`` resized to ``size`` (w, h), with its observations' pixels there. A frame of
        another shape (a video resized without keeping its aspect) is the map's lens scaled per axis
        (``Intrinsics.scaled_to``): its map image is scaled the same way."""
        key = (i, size)
        if key not in self._cache:
            image = self.map.image(i)
            h, w = image.shape
            xy = self.map.keypoints[self.map.rows(i)] * np.array([size[0] / w, size[1] / h], np.float32)
            if (w, h) != size:
                image = cv2.resize(image, size, interpolation=cv2.INTER_AREA if w > size[0] else cv2.INTER_LINEAR)
            self._cache[key] = MapView(image, xy)
            while len(self._cache) > self.CACHE_IMAGES:
                self._cache.popitem(last=False)
        self._cache.move_to_end(key)
        return self._cache[key]

    def follow(self, image: np.ndarray, camera: Camera, rvec: np.ndarray, tvec: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """(pixels in ``image``, their 3D points) of the nearest map images' points that Lucas-Kanade
        followed from their map image into ``image``, each started at its projection at the predicted pose
        (``rvec``, ``tvec``): each map point from the nearest image that sees it, at most
        ``project_points`` of them, spread over the frame."""
        c = self.config
        K, dist = camera.intrinsics.matrix(), camera.distortion
        R = cv2.Rodrigues(rvec)[0]
        nearest = self.map.cameras_near(pose_from_world_to_camera(R, np.ravel(tvec)), c.project_images,
                                        c.project_turn_deg)
        seeded = []
        for i in nearest:
            xyz = self.map.points3D[self.map.point_index[self.map.rows(i)]]
            in_front = (xyz @ R.T + np.ravel(tvec))[:, 2] > 0
            seeds = cv2.projectPoints(xyz, rvec, tvec, K, dist)[0].reshape(-1, 2)
            seeded.append((i, seeds, in_front))
        return self.followed(image, seeded)

    def follow_matched(self, image: np.ndarray, images: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """As :meth:`follow`, without a predicted pose: each map image's points start where a homography
        from ORB matches between that image and the frame carries them. Loose (a scene is not a plane)
        but within Lucas-Kanade's reach of the true pixel for a step of any length, where a prediction
        from the last pose falls short (rooftop's test frames: 13-220 px, up to 30 degrees, apart)."""
        size = (image.shape[1], image.shape[0])
        frame = orb_features(image)
        seeded = []
        for i in images:
            view = self.view(i, size)
            H = homography(view.orb, frame)
            if H is not None:
                seeds = cv2.perspectiveTransform(view.xy.reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2)
                seeded.append((i, seeds, np.ones(len(seeds), bool)))
        return self.followed(image, seeded)

    def followed(self, image: np.ndarray, seeded: list[tuple[int, np.ndarray, np.ndarray]]
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Lucas-Kanade from map images into ``image``: ``seeded`` holds (map image, where each of its
        observations starts in the frame, which may). Each map point from the first image that sees it
        inside the frame, at most ``project_points`` of them, spread over the frame."""
        c = self.config
        size = (image.shape[1], image.shape[0])
        candidates, seen = [], np.zeros(len(self.map.points3D), bool)
        for i, seeds, usable in seeded:
            view = self.view(i, size)
            points = self.map.point_index[self.map.rows(i)]
            todo = usable & ~seen[points] & np.all((seeds >= 0) & (seeds < size), axis=1)
            seen[points[todo]] = True
            if todo.any():
                candidates.append((view.image, view.xy[todo], seeds[todo], points[todo]))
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


@dataclass
class Features:
    """ORB keypoints (N, 2) and their binary descriptors (N, 32), or None where there are none."""

    xy: np.ndarray
    descriptors: np.ndarray | None


# ORB for the homography that seeds Lucas-Kanade without a predicted pose (3-4 ms a 480x270 image): a
# binary descriptor is enough to find the image's dominant motion, the map's own points do the rest
ORB_FEATURES = 500
ORB_RATIO = 0.8  # Lowe's ratio test on Hamming distances
HOMOGRAPHY_PX = 8.0  # RANSAC threshold: the homography only needs to bring each point within reach
MIN_HOMOGRAPHY_MATCHES = 12


def orb_features(image: np.ndarray) -> Features:
    keypoints, descriptors = cv2.ORB_create(ORB_FEATURES).detectAndCompute(image, None)
    return Features(np.float32([k.pt for k in keypoints]).reshape(-1, 2), descriptors)


def homography(a: Features, b: Features) -> np.ndarray | None:
    """The homography carrying image a's pixels to image b's from their ORB matches (ratio test, then
    RANSAC), or None with fewer than ``MIN_HOMOGRAPHY_MATCHES`` agreeing matches."""
    if a.descriptors is None or b.descriptors is None or min(len(a.xy), len(b.xy)) < 2:
        return None
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(a.descriptors, b.descriptors, k=2)
    good = [m for m, n in (p for p in pairs if len(p) == 2) if m.distance < ORB_RATIO * n.distance]
    if len(good) < MIN_HOMOGRAPHY_MATCHES:
        return None
    src = a.xy[[m.queryIdx for m in good]]
    dst = b.xy[[m.trainIdx for m in good]]
    H, inliers = cv2.findHomography(src, dst, cv2.RANSAC, HOMOGRAPHY_PX)
    if H is None or int(inliers.sum()) < MIN_HOMOGRAPHY_MATCHES:
        return None
    return H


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
