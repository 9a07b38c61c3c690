"""Refinement of PoseNet's pose against the map: map localisation on keyframes, KLT tracking between.

Per frame (:class:`Refiner.step`), given PoseNet's prediction:
  * map localisation (the first frame of a segment, when tracking is lost or too thin, when the tracked
    pose and PoseNet disagree beyond a gate, and every ``keyframe_every`` frames): the ``retrieve`` map
    images nearest by the model's feature, their descriptors matched with the frame's local features,
    then PnP + RANSAC and Levenberg-Marquardt refinement on the 2D-3D matches (and the focal length
    estimated with the pose where that explains clearly more matches: a zoomed or unknown camera). Too
    few inliers for a trusted pose: the few give a tentative one, the retrieved images' points are
    projected there and matched within a small window (search by projection, as ORB-SLAM relocalises),
    and the pose is solved again on those;
  * tracking against the map by projection (every frame with a predicted pose, before the others): the
    points of the map images nearest to the predicted pose are projected there and followed by
    Lucas-Kanade from their map image into the frame, then PnP (:mod:`reloc.stream.projection`): as
    drift-free as a map localisation at the cost of tracking, so most frames need no SIFT;
  * tracking (where that fails): the last inlier keypoints followed by pyramidal Lucas-Kanade, with a
    forward-backward check, and PnP on the tracked 2D-3D pairs. Lucas-Kanade starts at the points'
    projections at the pose a constant-velocity model predicts (:class:`ConstantVelocity`), so steps
    longer than its window reaches are followed, and from where the points were if that fails. A track
    that has turned more than ``track_turn_deg`` from its map fix goes back to the map: points followed
    across a large change of viewpoint drift.
Every result says its source (one of ``SOURCES``), its inliers and the covariance of its
position and orientation (from the PnP Jacobian), so the filter can weigh it. When both fail the frame
keeps PoseNet's pose: no frame is dropped.
"""

from __future__ import annotations

import threading
from collections import Counter
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from reloc.colmap import load_pycolmap
from reloc.datasets import Intrinsics
from reloc.datasets.lens import Camera
from reloc.geometry import Pose, pose_from_world_to_camera, position_error, rotation_error_deg
from reloc.posenet.preprocess import shrink
from reloc.stream.local_features import (
    OPENCV_CONTRAST_THRESHOLD,
    LocalFeatureExtractor,
    LocalFeatures,
    grey,
    lucas_kanade_both_ways,
    match,
    match_near,
    nearest_by_cosine,
)
from reloc.stream.map_store import Map, working_size
from reloc.stream.pose_filter import MeasurementNoise
from reloc.stream.projection import ProjectionTracker

MIN_POSITION_STD = 1e-3  # scene units: the map's own points are not better than this
MIN_ROTATION_STD_DEG = 0.02
# Where a refined pose came from: map localisation (SIFT, PnP), tracking against the map by projection,
# tracking from the last frame, or PoseNet's own pose.
SOURCES = ("map", "projected", "tracked", "posenet")
SEED_TURN_DEG = 45.0  # map images looking farther from the seeding pose's way are not seeded from


@dataclass(frozen=True)
class RefineConfig:
    retrieve: int = 4  # map images matched against a keyframe
    keyframe_every: int = 10  # frames between two map localisations while tracking holds
    # ... or sooner, once the tracked camera has turned this far from its map fix: points followed across
    # a large change of viewpoint drift (0.1-0.3 u on an orbit where the map gives 0.01 u)
    track_turn_deg: float = 10.0
    # When a map localisation's answer is used: 0 at once (inside the frame that asked); N > 0 exactly N
    # frames later (the deterministic mode of tests and benchmarks); "live" (``live=True``) whenever the
    # worker has it, never waited for.
    latency_frames: int = 0
    live: bool = False
    min_inliers: int = 30  # fewer PnP inliers: the pose is not trusted
    # Below min_inliers a pose with this many is a start for search by projection (ORB-SLAM's relocalisation):
    # the map points of the retrieved images are projected there and matched within search_px; the
    # pose is then solved again on those matches and kept only with min_inliers.
    tentative_inliers: int = 12
    search_px: float = 10.0
    min_tracked: int = 40  # fewer points left after tracking: localise against the map instead
    # Tracking against the map by projection: the points of this many map images nearest to the predicted
    # pose, among those looking within project_turn_deg of its way (0 images: off)
    project_images: int = 4
    project_turn_deg: float = 30.0
    project_window: int = 7  # Lucas-Kanade window (px) between a map image and the frame
    project_points: int = 300  # points followed at most, spread over the frame (each costs ~10 us a level)
    project_ransac_px: float = 2.0  # PnP inlier threshold on those tracks
    # Map localisation first tries the points of this many map images nearest to the last pose (else to
    # PoseNet's), seeded by an ORB homography instead of a predicted pose, then SIFT where that fails
    # (0: SIFT alone)
    seed_images: int = 2
    ransac_px: float = 4.0  # RANSAC inlier threshold at the working resolution
    ransac_iterations: int = 500
    fb_px: float = 1.0  # forward-backward error above which a tracked point is dropped
    klt_window: int = 21
    klt_levels: int = 3
    gate_fraction: float = 0.25  # disagreement with PoseNet beyond this fraction of the scene extent ...
    gate_deg: float = 45.0  # ... or these many degrees: localise against the map
    max_width: int = 640  # frames are downscaled to at most this width for matching and tracking
    max_off_map: float = 0.5  # a map pose farther than this fraction of the map's extent from every map
    #                            camera is refused (wrong intrinsics or wrong matches put it far outside)
    covariance_inflation: float = 3.0  # the linearised PnP covariance is optimistic (map and match errors)
    lens_gain: float = 1.25  # a pose with the focal length estimated (P4Pf) replaces the map lens's when it
    #                          explains this many times the matches (a zoomed or unknown camera)


@dataclass
class Refined:
    pose: Pose
    source: str  # one of SOURCES
    inliers: int = 0
    position_cov: np.ndarray | None = None  # (3, 3) scene units²; None for PoseNet's own pose
    rotation_std_deg: float | None = None
    keypoints: np.ndarray | None = None  # (N, 2) inlier pixels in the frame, for the recording
    fix_time_s: float | None = None  # the time of the frame of the map localisation this pose rests on
    late: LateFix | None = None  # live: a map answer for an earlier frame, to fuse at its own time
    map_failure: str | None = None  # why the map localisation answered in this frame failed (FAILURES)

    @property
    def noise(self) -> MeasurementNoise | None:
        """The filter's measurement noise of a geometric pose (None for PoseNet's own: the filter knows it);
        a fresh map localisation restarts a filter that disagrees with it."""
        if self.position_cov is None:
            return None
        floor = MIN_POSITION_STD**2 * np.eye(3)
        return MeasurementNoise(self.position_cov + floor, max(self.rotation_std_deg, MIN_ROTATION_STD_DEG),
                                trusted=self.source == "map")


@dataclass
class PnPSolution:
    pose: Pose
    inliers: np.ndarray  # indices into the correspondences
    position_cov: np.ndarray
    rotation_std_deg: float
    rvec: np.ndarray
    tvec: np.ndarray
    camera: Camera | None = None  # the lens the pose was solved with, when not the one it was given


def solve_pnp(xy: np.ndarray, xyz: np.ndarray, camera: Camera, config: RefineConfig,
              guess: tuple[np.ndarray, np.ndarray] | None = None) -> PnPSolution | None:
    """RANSAC PnP (P3P hypotheses, or iterations from ``guess``) then :func:`refine_pnp` on the inliers;
    None below ``min_inliers``."""
    if len(xy) < max(config.min_inliers, 6):
        return None
    K, dist = camera.intrinsics.matrix(), camera.distortion
    obj, img = np.ascontiguousarray(xyz, np.float64), np.ascontiguousarray(xy, np.float64)
    cv2.setRNGSeed(0)  # RANSAC samples repeatably: the same frames give the same poses
    use_guess = guess is not None
    rvec0, tvec0 = (guess[0].copy(), guess[1].copy()) if use_guess else (None, None)
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        obj, img, K, dist, rvec0, tvec0, useExtrinsicGuess=use_guess, iterationsCount=config.ransac_iterations,
        reprojectionError=config.ransac_px, confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE if use_guess
        else cv2.SOLVEPNP_AP3P)
    if not ok or inliers is None or len(inliers) < config.min_inliers:
        return None
    return refine_pnp(obj, img, camera, config, rvec, tvec, inliers[:, 0])


def refine_pnp(obj: np.ndarray, img: np.ndarray, camera: Camera, config: RefineConfig, rvec: np.ndarray,
               tvec: np.ndarray, inliers: np.ndarray | None = None) -> PnPSolution | None:
    """Levenberg-Marquardt on the inliers (all correspondences if None), the inliers re-selected by the
    refined reprojection, and the covariance of the result; None below ``min_inliers``."""
    K, dist = camera.intrinsics.matrix(), camera.distortion
    inliers = np.arange(len(obj)) if inliers is None else inliers
    for _ in range(2):
        if len(inliers) < config.min_inliers:
            return None
        rvec, tvec = cv2.solvePnPRefineLM(obj[inliers], img[inliers], K, dist, rvec, tvec)
        inliers = np.flatnonzero(np.linalg.norm(reprojection(obj, rvec, tvec, K, dist) - img, axis=1)
                                 < config.ransac_px)
    if len(inliers) < config.min_inliers:
        return None
    pose = pose_from_world_to_camera(cv2.Rodrigues(rvec)[0], tvec.ravel())
    position_cov, rotation_std = pnp_covariance(obj[inliers], img[inliers], rvec, tvec, K, dist)
    inflation = config.covariance_inflation
    return PnPSolution(pose, inliers, position_cov * inflation**2, rotation_std * inflation, rvec, tvec)


def with_estimated_focal(xy: np.ndarray, xyz: np.ndarray, camera: Camera, config: RefineConfig,
                         fixed: PnPSolution | None) -> PnPSolution | None:
    """The pose and focal length together (COLMAP's P4Pf in LO-RANSAC, then refinement), when they
    explain ``lens_gain`` times the matches that ``camera``'s focal length does (``fixed``): a camera
    zoomed, or not the map's. The principal point and distortion stay the camera's. None otherwise."""
    fixed_inliers = 0 if fixed is None else len(fixed.inliers)
    needed = max(config.min_inliers, config.lens_gain * fixed_inliers)
    if len(xy) < needed:  # no focal length can explain enough more matches: skip the RANSAC
        return None
    pycolmap = load_pycolmap()
    k = camera.intrinsics
    dist = np.zeros(4) if len(camera.distortion) == 0 else np.asarray(camera.distortion, float)[:4]
    lens = pycolmap.Camera(model="OPENCV", width=k.width, height=k.height, params=[k.fx, k.fy, k.cx, k.cy, *dist])
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.estimate_focal_length = True
    estimation.ransac.max_error = config.ransac_px
    estimation.ransac.random_seed = 0
    estimation.ransac.max_num_trials = config.ransac_iterations
    refinement = pycolmap.AbsolutePoseRefinementOptions()
    refinement.refine_focal_length = True
    found = pycolmap.estimate_and_refine_absolute_pose(np.asarray(xy, float), np.asarray(xyz, float), lens,
                                                       estimation, refinement)
    if found is None or int(np.sum(found["inlier_mask"])) < needed:
        return None
    scale = float(np.mean(lens.params[:2])) / float(np.mean([k.fx, k.fy]))
    zoomed = Camera(replace(k, fx=k.fx * scale, fy=k.fy * scale), camera.distortion)
    m = found["cam_from_world"].matrix()
    rvec, tvec = cv2.Rodrigues(m[:, :3])[0], m[:, 3:].copy()
    obj, img = np.ascontiguousarray(xyz, np.float64), np.ascontiguousarray(xy, np.float64)
    solution = refine_pnp(obj, img, zoomed, config, rvec, tvec, np.flatnonzero(found["inlier_mask"]))
    return None if solution is None else replace(solution, camera=zoomed)


def reprojection(obj: np.ndarray, rvec, tvec, K, dist) -> np.ndarray:
    return cv2.projectPoints(obj, rvec, tvec, K, dist)[0].reshape(-1, 2)


def pnp_covariance(obj, img, rvec, tvec, K, dist) -> tuple[np.ndarray, float]:
    """First-order covariance of the camera centre (3x3) and the rotation's std (degrees), from the
    reprojection Jacobian and the residuals' variance: cov(r, t) = s² (JᵀJ)⁻¹, then through C = -Rᵀt."""
    projected, jac = cv2.projectPoints(obj, rvec, tvec, K, dist)
    residual = projected.reshape(-1, 2) - img
    J = jac[:, :6]
    dof = max(2 * len(obj) - 6, 1)
    s2 = float((residual**2).sum()) / dof
    cov = s2 * np.linalg.pinv(J.T @ J)
    def centre(r, t):
        return -cv2.Rodrigues(r)[0].T @ t

    c0 = centre(rvec, tvec).ravel()
    Jc = np.zeros((3, 6))
    for k in range(3):  # rotation part numerically, translation part is -Rᵀ
        dr = np.zeros((3, 1))
        dr[k] = 1e-6
        Jc[:, k] = (centre(rvec + dr, tvec).ravel() - c0) / 1e-6
    Jc[:, 3:] = -cv2.Rodrigues(rvec)[0].T
    position_cov = Jc @ cov @ Jc.T
    rotation_std = float(np.degrees(np.sqrt(max(np.trace(cov[:3, :3]) / 3, 0.0))))
    return position_cov, rotation_std


NOT_LOCALISED = (None, np.zeros((0, 2)), np.zeros((0, 3)))  # MapLocalizer.localize's answer on failure
# Why a map localisation failed: too few keypoints in the frame, too few of them matched to the retrieved
# map images (tentative_inliers 3D points), PnP found no pose with min_inliers inliers, or the pose lies
# far from every map camera (a wrong lens or wrong matches).
FAILURES = ("few keypoints", "few matches", "pnp", "off the map")


class MapLocalizer:
    """One frame against the map: retrieval (by the model's feature and near PoseNet's pose), matching of
    the frame's local features with the retrieved images', PnP on the 2D-3D matches."""

    def __init__(self, the_map: Map, config: RefineConfig = RefineConfig()):
        self.map = the_map
        self.config = config
        info = the_map.info.get("config", {})
        self.extract = LocalFeatureExtractor(info.get("max_keypoints", 1024),
                                             info.get("contrast_threshold", OPENCV_CONTRAST_THRESHOLD))
        self.descriptors = the_map.descriptors.astype(np.float32)
        self.working_width = min(config.max_width, the_map.camera.intrinsics.width)
        extent = float(np.linalg.norm(np.ptp(the_map.positions, axis=0)))
        self.max_distance = config.max_off_map * extent
        self.last_failure: str | None = None

    def working_view(self, rgb: np.ndarray, camera: Camera) -> tuple[np.ndarray, Camera]:
        """The frame as matching and tracking see it: grey, at most ``max_width`` wide and no wider than
        the map's images (a larger frame holds no detail the map could match), with its camera."""
        size = working_size(rgb.shape[1], rgb.shape[0], self.working_width)
        return grey(shrink(rgb, size)), camera.at_size(*size)  # as the map's images were made

    def candidate_images(self, feature: np.ndarray, prior: Pose | None) -> np.ndarray:
        """The map images nearest by the model's feature, and with a recent pose the map cameras nearest
        to it that look the same way (retrieval alone fails where PoseNet's feature is ambiguous)."""
        k = self.config.retrieve
        images = list(nearest_by_cosine(feature, self.map.retrieval, k))
        if prior is not None:
            images += self.map.cameras_near(prior, k, max_turn_deg=45.0)
        return np.array(list(dict.fromkeys(images)))

    def localize(self, grey_image: np.ndarray, camera: Camera, feature: np.ndarray,
                 prior: Pose | None = None) -> tuple[PnPSolution | None, np.ndarray, np.ndarray]:
        """(solution or None, its inlier keypoints, their 3D points) at the working resolution. On failure
        ``last_failure`` names why (one of ``FAILURES``), for the thread that called it."""
        self.last_failure = None
        query = self.extract(grey_image)
        if len(query) < self.config.min_inliers:
            return self._failed("few keypoints")
        rows = np.concatenate([self.map.rows(i) for i in self.candidate_images(feature, prior)])
        m = match(query.descriptors, self.descriptors[rows])
        points = self.map.point_index[rows[m[:, 1]]]
        # one 2D keypoint per 3D point: the same point is often matched through several map images
        _, first = np.unique(points, return_index=True)
        if len(first) < self.config.tentative_inliers:
            return self._failed("few matches")
        xy, xyz = query.xy[m[first, 0]], self.map.points3D[points[first]]
        solution = solve_pnp(xy, xyz, camera, self.config)
        if solution is None:
            xy, xyz, solution = self.searched_by_projection(query, rows, camera, xy, xyz)
        other_lens = with_estimated_focal(xy, xyz, camera, self.config, solution)
        if other_lens is not None:
            solution, camera = other_lens, other_lens.camera
        if solution is None:
            return self._failed("pnp")
        if not self.near_the_map(solution.pose):
            return self._failed("off the map")
        return solution, xy[solution.inliers], xyz[solution.inliers]

    def searched_by_projection(self, query: LocalFeatures, rows: np.ndarray, camera: Camera, xy: np.ndarray,
                               xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, PnPSolution | None]:
        """Too few inliers for a pose: from a tentative pose (``tentative_inliers``), every 3D point of
        the retrieved images (``rows``) is projected and matched with the most similar query keypoint
        within ``search_px`` (passing a ratio test among those), and the pose solved again from the
        tentative one on those matches. (matches' pixels, their points, solution or None)."""
        c = self.config
        tentative = solve_pnp(xy, xyz, camera, replace(c, min_inliers=c.tentative_inliers))
        if tentative is None:
            return xy, xyz, None
        K, dist = camera.intrinsics.matrix(), camera.distortion
        points = self.map.point_index[rows]
        in_front = (cv2.Rodrigues(tentative.rvec)[0] @ self.map.points3D[points].T + tentative.tvec).T[:, 2] > 0
        rows, points = rows[in_front], points[in_front]
        if len(rows) == 0:
            return xy, xyz, None
        projected = reprojection(self.map.points3D[points], tentative.rvec, tentative.tvec, K, dist)
        pairs = match_near(projected, self.descriptors[rows], query, c.search_px)
        pairs[:, 0] = points[pairs[:, 0]]  # (map point, query keypoint)
        pairs = pairs[np.sort(np.unique(pairs[:, 0], return_index=True)[1])]  # one keypoint per point
        xy, xyz = query.xy[pairs[:, 1]], self.map.points3D[pairs[:, 0]]
        return xy, xyz, solve_pnp(xy, xyz, camera, c, (tentative.rvec, tentative.tvec))

    def _failed(self, why: str) -> tuple:
        self.last_failure = why
        return NOT_LOCALISED

    def near_the_map(self, pose: Pose) -> bool:
        return float(np.min(np.linalg.norm(self.map.positions - pose.position, axis=1))) <= self.max_distance


class Tracker:
    """Pyramidal Lucas-Kanade on the inlier keypoints of the last frame, keeping their 3D points."""

    def __init__(self, config: RefineConfig):
        self.config = config
        self.reset()

    def reset(self) -> None:
        self.image: np.ndarray | None = None
        self.xy = np.zeros((0, 2), np.float32)
        self.xyz = np.zeros((0, 3))
        self.rvec = self.tvec = None
        self.solution: PnPSolution | None = None

    @property
    def active(self) -> bool:
        return self.image is not None and len(self.xy) >= self.config.min_tracked

    def start(self, image: np.ndarray, xy: np.ndarray, xyz: np.ndarray, solution: PnPSolution) -> None:
        self.image = image
        self.xy = np.asarray(xy, np.float32)
        self.xyz = np.asarray(xyz)
        self.rvec, self.tvec = solution.rvec, solution.tvec
        self.solution = solution  # the pose of ``image``

    def track(self, image: np.ndarray, camera: Camera, predicted: tuple | None = None) -> PnPSolution | None:
        """The pose of ``image`` from the points followed into it. ``predicted`` (rvec, tvec): where the
        motion model expects the camera; the points start at their projections there, so a step longer
        than Lucas-Kanade's reach is followed, and from where they were if that fails."""
        if image.shape != self.image.shape:  # photos of several sizes: nothing to follow between them
            self.reset()
            return None
        for guess in ([predicted] if predicted is not None else []) + [None]:
            solution, xy, xyz = self.follow(image, camera, guess)
            if solution is not None:
                self.start(image, xy[solution.inliers], xyz[solution.inliers], solution)
                return solution
        self.reset()
        return None

    def follow(self, image: np.ndarray, camera: Camera, guess: tuple | None) -> tuple:
        """(PnP solution or None, followed pixels, their 3D points): Lucas-Kanade from the last image to
        ``image``, forward and back, started at the points' projections at ``guess`` (else where they were)."""
        c = self.config
        seeds = None
        if guess is not None:
            seeds = reprojection(self.xyz, *guess, camera.intrinsics.matrix(), camera.distortion)
        moved, keep = lucas_kanade_both_ways(self.image, image, self.xy, seeds, c.klt_window, c.klt_levels, c.fb_px)
        xy, xyz = moved[keep], self.xyz[keep]
        return solve_pnp(xy, xyz, camera, c, guess or (self.rvec, self.tvec)), xy, xyz


class ConstantVelocity:
    """The camera's motion between the last two consecutive frames that had a geometric pose, applied once
    more to predict the next frame's pose (ORB-SLAM's motion model): where tracking starts when the camera
    moves farther between frames than Lucas-Kanade reaches (rooftop's test frames: ~47 px)."""

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self.last: tuple[np.ndarray, np.ndarray] | None = None  # world-to-camera (R, t) of the last frame
        self.step: tuple[np.ndarray, np.ndarray] | None = None  # its motion from the frame before

    def update(self, solution: PnPSolution | None, frames: int = 1) -> None:
        """After each frame: its pose, or None (a frame without one breaks the chain of frames).
        ``frames`` > 1: the pose is that many frames after the last one (the step is split evenly)."""
        if solution is None:
            self.reset()
            return
        R, t = cv2.Rodrigues(solution.rvec)[0], solution.tvec.reshape(3, 1)
        if self.last is not None:
            R0, t0 = self.last
            Rd, td = R @ R0.T, t - R @ R0.T @ t0
            if frames > 1:  # small steps: a fraction of the rotation's angle, of the translation
                Rd, td = cv2.Rodrigues(cv2.Rodrigues(Rd)[0] / frames)[0], td / frames
            self.step = (Rd, td)
        self.last = (R, t)

    def last_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(rvec, tvec) of the last frame."""
        R, t = self.last
        return cv2.Rodrigues(R)[0], t

    def predict(self, frames: int = 1) -> tuple[np.ndarray, np.ndarray] | None:
        """(rvec, tvec) of the frame ``frames`` after the last, or None without two consecutive poses."""
        if self.step is None:
            return None
        (Rd, td), (R, t) = self.step, self.last
        for _ in range(frames):
            R, t = Rd @ R, Rd @ t + td
        return cv2.Rodrigues(R)[0], t


@dataclass
class LateFix:
    """A map localisation's answer for the frame at ``time_s``, which the stream has passed."""

    time_s: float
    pose: Refined


@dataclass
class MapJob:
    """A map localisation under way (in the worker, or done at once), and the frames seen since its own."""

    result: Future | None  # set once submitted
    images: list[np.ndarray]  # grey working images from the job's frame on (the main thread appends)
    time_s: float = 0.0  # the job's frame
    stale: threading.Event = field(default_factory=threading.Event)  # its answer will not be used

    def abandon(self) -> None:
        """The stream has moved on (a new segment): the worker drops the job at its next check, so that
        the next segment's job does not queue behind it."""
        self.stale.set()
        self.result.cancel()


@dataclass
class Carried:
    """Live: the worker's answer, tracked by the worker through the frames that came meanwhile."""

    fix: PnPSolution  # at the job's frame
    tracker: Tracker | None  # at ``images[upto]``; None when the track broke on the way or was not carried
    motion: ConstantVelocity  # the carried poses' motion, up to ``images[upto]``
    upto: int
    camera: Camera


class Refiner:
    """The per-frame choice between map localisation, tracking and PoseNet (see the module docstring).

    When map localisation's answer is used (``RefineConfig.latency_frames`` / ``live``):
      * at once (offline ``reloc.run``): it runs in the calling thread, inside the frame that asked;
      * ``latency_frames`` N > 0 (``reloc.run --latency-frames N``): in a worker thread while the stream
        goes on; the answer is taken up exactly N frames later (waiting for it if need be) and carried to
        the current frame by tracking through the frames in between, so the poses do not depend on the
        machine's speed;
      * live (``reloc.run --live``): in a worker thread, never waited for; when the frame that asked had
        no pose, the worker also carries its answer through the frames that came meanwhile (by projection,
        :meth:`carry`), and the first frame that finds it done takes the track over. The answer itself
        comes back as a ``LateFix``, for the filter to fuse at its own time. A job whose segment the stream
        has left (a gap) is abandoned, so that the worker turns to the new segment's frame at once.
    """

    def __init__(self, the_map: Map, extent: float, config: RefineConfig = RefineConfig()):
        self.config = config
        self.localizer = MapLocalizer(the_map, config)
        self.tracker = Tracker(config)
        self.projector = ProjectionTracker(the_map, config)
        self.projection_pnp = replace(config, ransac_px=config.project_ransac_px)  # PnP on its tracks
        self.seeder = ProjectionTracker(the_map, config)  # map localisation's own: it may run in the worker
        self.motion = ConstantVelocity()
        self.extent = extent
        background = config.live or config.latency_frames > 0
        self.worker = ThreadPoolExecutor(1, thread_name_prefix="reloc-map") if background else None
        self.job: MapJob | None = None
        self.since_map = 0
        self.fix_pose: Pose | None = None  # the map fix the track rests on
        self.last_pose: Pose | None = None  # the last geometric pose of this segment (a retrieval prior)
        self.fix_time_s: float | None = None  # the frame time of the map answer the track rests on
        self.lens: Camera | None = None  # the focal length map localisation found, when not the frame's
        self.failures: Counter[str] = Counter()  # failed map localisations by cause (FAILURES)
        self.map_failure: str | None = None  # the cause of this frame's failed map localisation

    def close(self) -> None:
        if self.worker is not None:
            self.worker.shutdown(wait=True, cancel_futures=True)

    def reset(self) -> None:
        self.tracker.reset()
        self.motion.reset()
        if self.job is not None:  # a localisation of the previous segment is not used
            self.job.abandon()
            self.job = None
        self.last_pose = self.fix_time_s = self.fix_pose = None

    def frame_camera(self, intrinsics: Intrinsics | None, distortion: np.ndarray | None = None) -> Camera:
        """The frame's own intrinsics (known: a dataset's, per image) with its own distortion or the map's,
        else the lens map localisation found (a zoomed or unknown camera), else the map's lens."""
        cam = self.localizer.map.camera
        if intrinsics is not None:
            return Camera(intrinsics, cam.distortion if distortion is None else distortion)
        return self.lens or cam

    def step(self, rgb: np.ndarray, posenet: Pose, feature: np.ndarray, new_segment: bool,
             intrinsics: Intrinsics | None = None, time_s: float = 0.0,
             distortion: np.ndarray | None = None) -> Refined:
        image, camera = self.localizer.working_view(rgb, self.frame_camera(intrinsics, distortion))
        self.map_failure = None
        if new_segment:
            self.reset()
        solution = source = late = None  # source is only read once there is a solution
        taken_over = False  # the worker's carried track (and its motion, this frame's pose in it) is ours
        if self.job is not None:
            self.job.images.append(image)
            if self.config.live:
                if self.job.result.done():
                    solution, late = self.take_over(camera)
                    taken_over = solution is not None
                    source = "map" if taken_over else None
            elif len(self.job.images) > self.config.latency_frames:
                solution, source = self.take_up(camera), "map"
        if solution is None and self.config.project_images and self.motion.last is not None:
            solution, source = self.projected(image, camera, time_s), "projected"
        if solution is None and self.tracker.active:
            solution, source = self.tracker.track(image, camera, self.motion.predict()), "tracked"
            self.since_map += 1
        turned = source == "tracked" and solution is not None and self.fix_pose is not None and \
            rotation_error_deg(solution.pose, self.fix_pose) > self.config.track_turn_deg
        due = self.since_map >= self.config.keyframe_every - 1 or turned
        if self.job is None and (solution is None or due or self.disagrees(solution.pose, posenet)):
            self.job = MapJob(None, [image], time_s)  # the worker reads the images the main thread appends
            self.job.result = self.submit(self.job, camera, feature, posenet, carry=solution is None)
            if self.worker is None:
                mapped = self.take_up(camera)
                if mapped is not None:
                    solution, source = mapped, "map"
        if not taken_over:
            self.motion.update(solution)
        if solution is None:
            return Refined(posenet, "posenet", fix_time_s=self.fix_time_s if self.tracker.active else None,
                           late=late, map_failure=self.map_failure)
        self.last_pose = solution.pose
        scale = rgb.shape[1] / image.shape[1]  # keypoints are reported in the frame's own pixels
        return Refined(solution.pose, source, len(solution.inliers), solution.position_cov,
                       solution.rotation_std_deg, self.tracker.xy * scale, self.fix_time_s, late,
                       self.map_failure)

    def projected(self, image: np.ndarray, camera: Camera, time_s: float) -> PnPSolution | None:
        """The frame tracked against the map by projection from the predicted pose (the last frame's when
        there is no velocity yet); a map fix of its own, so the track restarts from it."""
        found = self.project(self.projector, image, camera, self.motion.predict() or self.motion.last_pose())
        if found is None:
            return None
        solution, xy, xyz = found
        self.tracker.start(image, xy, xyz, solution)
        self.since_map, self.fix_time_s, self.fix_pose = 0, time_s, solution.pose
        return solution

    def project(self, projector: ProjectionTracker, image: np.ndarray, camera: Camera,
                predicted: tuple[np.ndarray, np.ndarray]) -> tuple | None:
        """(solution, its inlier pixels, their 3D points) of the map points projected at ``predicted``
        (rvec, tvec) and followed into ``image``, PnP on them; None if that fails or lands off the map."""
        xy, xyz = projector.follow(image, camera, *predicted)
        solution = solve_pnp(xy, xyz, camera, self.projection_pnp, predicted)
        if solution is None or not self.localizer.near_the_map(solution.pose):
            return None
        return solution, xy[solution.inliers], xyz[solution.inliers]

    def failed(self, cause: str) -> None:
        """A map localisation answered in this frame failed: counted for the summary, named for the frame."""
        self.failures[cause] += 1
        self.map_failure = cause

    def submit(self, job: MapJob, camera: Camera, feature: np.ndarray, posenet: Pose, carry: bool = True) -> Future:
        """The map localisation of the job's frame: done at once, or a job for the worker. Live, the worker
        also carries its answer to the newest frame when ``carry`` (this frame had no pose: the answer is
        needed; else the main thread's own track goes on and the answer goes to the filter only)."""
        near, prior = self.last_pose or posenet, self.last_pose
        if self.config.live:
            return self.worker.submit(self.localize_and_carry, job, camera, feature, near, prior, carry=carry)
        args = (job.images[0], camera, feature, near, prior)
        if self.worker is not None:
            return self.worker.submit(self.map_localize, *args)
        done: Future = Future()
        done.set_result(self.map_localize(*args))
        return done

    def map_localize(self, image: np.ndarray, camera: Camera, feature: np.ndarray, near: Pose,
                     prior: Pose | None, stale: threading.Event | None = None
                     ) -> tuple[PnPSolution | None, np.ndarray, np.ndarray]:
        """The frame against the map: the map images nearest to ``near`` seeded by ORB (``seeded``), else
        SIFT (``MapLocalizer.localize``, retrieval by ``feature`` and near ``prior``), unless the job has
        gone ``stale`` by then."""
        found = self.seeded(image, camera, near)
        if found[0] is not None or (stale is not None and stale.is_set()):
            return found
        return self.localizer.localize(image, camera, feature, prior)

    def seeded(self, image: np.ndarray, camera: Camera, near: Pose) -> tuple:
        """Map localisation without SIFT (~30 ms where SIFT takes ~75, rooftop's test frames, AMD EPYC):
        the points of the ``seed_images`` map images nearest to ``near`` (the last pose, else PoseNet's),
        seeded by an ORB homography and followed by Lucas-Kanade, give a first pose; tracking by projection
        from it gives the pose. As precise as SIFT (rooftop's test frames from PoseNet's pose: median 0.011 u,
        SIFT 0.017 u) on fewer frames (49 of 70, SIFT 66): SIFT takes the rest."""
        if not self.config.seed_images:
            return NOT_LOCALISED
        images = self.seeder.map.cameras_near(near, self.config.seed_images, SEED_TURN_DEG)
        xy, xyz = self.seeder.follow_matched(image, images)
        first = solve_pnp(xy, xyz, camera, self.projection_pnp)
        if first is None:
            return NOT_LOCALISED
        return self.project(self.seeder, image, camera, (first.rvec, first.tvec)) or NOT_LOCALISED

    def localize_and_carry(self, job: MapJob, camera: Camera, feature: np.ndarray, near: Pose,
                           prior: Pose | None, carry: bool = True) -> Carried | None:
        """Live, in the worker: localise the job's frame (its first image), then (``carry``) carry the answer through the frames
        the main thread appended meanwhile (:meth:`carry`), in at most two rounds (on a loaded CPU the carry
        may not outpace the camera: the worker would chase the newest frame for ever). A job gone stale
        stops at the next step."""
        solution, xy, xyz = self.map_localize(job.images[0], camera, feature, near, prior, job.stale)
        if solution is None or job.stale.is_set():
            return None
        images = job.images
        camera = solution.camera or camera
        motion = ConstantVelocity()
        motion.update(solution)
        if not carry:  # the main thread's own track goes on: the answer is for the filter only
            return Carried(solution, None, motion, 0, camera)
        tracker = Tracker(self.config)
        tracker.start(images[0], xy, xyz, solution)
        upto = 0
        for _ in range(2):
            end = len(images)
            while upto + 1 < end and not job.stale.is_set():
                if self.carry(self.seeder, tracker, motion, images[upto + 1], camera) is None:
                    return Carried(solution, None, motion, upto, camera)
                upto += 1
        return Carried(solution, tracker, motion, upto, camera)

    def carry(self, projector: ProjectionTracker, tracker: Tracker, motion: ConstantVelocity, image: np.ndarray,
              camera: Camera, frames: int = 1) -> PnPSolution | None:
        """A late answer's pose ``frames`` frames on, into ``image``: by projection from the pose the motion
        predicts (the frames came at the camera's rate, so steps are as long as the camera's: rooftop's test
        frames ~47 px, too far for Lucas-Kanade alone), else by the tracker from the last image; the tracker
        and the motion move on with it."""
        found = self.project(projector, image, camera, motion.predict(frames) or motion.last_pose())
        if found is None:
            solution = tracker.track(image, camera, motion.predict(frames)) if tracker.active else None
        else:
            solution = found[0]
            tracker.start(image, found[1], found[2], solution)
        motion.update(solution, frames)
        return solution

    def take_over(self, camera: Camera) -> tuple[PnPSolution | None, LateFix | None]:
        """Live: the worker's finished answer. Its track is carried to the current frame (the last of the
        job's images) and replaces ours; the answer itself is returned as a LateFix for the filter."""
        job, self.job = self.job, None
        carried: Carried | None = job.result.result()
        if carried is None:
            self.failed(self.localizer.last_failure)
            return None, None
        fix = carried.fix
        late = LateFix(job.time_s, Refined(fix.pose, "map", len(fix.inliers), fix.position_cov,
                                           fix.rotation_std_deg, fix_time_s=job.time_s))
        if carried.fix.camera is not None:  # a zoomed or unknown camera: track with its lens from now on
            self.lens = carried.camera
        if carried.tracker is None:
            return None, late
        rest = len(job.images) - 1 - carried.upto  # frames since the worker's last
        solution = carried.tracker.solution  # the worker carried it up to this very frame
        if rest:  # one step to the newest frame (each costs a projection in this frame's time)
            solution = self.carry(self.projector, carried.tracker, carried.motion, job.images[-1], carried.camera,
                                  rest)
            if solution is None:
                return None, late
        self.tracker, self.motion = carried.tracker, carried.motion
        self.since_map, self.fix_time_s, self.fix_pose = 0, job.time_s, fix.pose
        return solution, late

    def take_up(self, camera: Camera) -> PnPSolution | None:
        """The finished job's pose carried to the current frame: the track restarts from the job's frame
        and follows the frames seen since. None when the localisation or that tracking failed."""
        job, self.job = self.job, None
        solution, xy, xyz = job.result.result()
        if solution is None:
            self.failed(self.localizer.last_failure)  # the worker is idle: no other call ran since
            return None
        if solution.camera is not None:  # a zoomed or unknown camera: track with its lens from now on
            self.lens = camera = solution.camera
        self.tracker.start(job.images[0], xy, xyz, solution)
        fix_pose = solution.pose
        for later in job.images[1:]:
            solution = self.tracker.track(later, camera)
            if solution is None:
                return None
        self.since_map, self.fix_time_s, self.fix_pose = 0, job.time_s, fix_pose
        return solution

    def disagrees(self, pose: Pose, posenet: Pose) -> bool:
        return (position_error(pose, posenet) > self.config.gate_fraction * self.extent
                or rotation_error_deg(pose, posenet) > self.config.gate_deg)
