"""What the matches of frames near in time say about a model, on time-ordered input (``reloc.label``):

    chain model (pairs of frames <= window apart) ──verify_long_range_pairs──► loop closures and other
        long-range pairs whose relative pose contradicts the chain are deleted from the database, unless
        the full model confirms them (rotation_gaps: its rotation against the pair's own matches)
    mapped model ──disagreements_with_neighbours──► consecutive frames whose relative rotation
        contradicts the one their own matches give: a fold (then mapped again, see ``reloc.label``)
    mapped model ──confirmed_steps──► steps beyond a walking camera's bounds that the two frames' own
        matches confirm (photos: kept)
    database ──consecutive_overlap──► whether an image folder is in time order at all

Repetitive texture and symmetric objects make two far-apart frames look alike; a wrong long-range match
then wins against the correct neighbours and flips a piece of the trajectory. Neighbours in time rarely
lie, so they are the referee. The checks on the poses alone are ``reloc.label.sequence``'s.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import pairwise
from pathlib import Path

import numpy as np

from reloc.colmap import camera_pose, load_pycolmap, observed_point_ids
from reloc.geometry import Pose, pose_from_world_to_camera, rotation_error_deg
from reloc.label.sequence import Step, ordered_poses
from reloc.label.sfm.match import verified_name_pairs


def _pose_from_pair(chain, observed: np.ndarray, target_camera, keypoints: np.ndarray, matches: np.ndarray,
                    min_inliers: int) -> Pose | None:
    """The target frame's pose in the chain model from one pair's matches: the target keypoints matched
    to source keypoints that observe chain points (``observed``: the source's ``observed_point_ids``),
    by PnP. None when too few support it."""
    ids = observed[matches[:, 0]]
    keep = ids >= 0
    if keep.sum() < min_inliers:
        return None
    xyz = np.array([chain.points3D[int(i)].xyz for i in ids[keep]])
    xy = keypoints[matches[keep, 1], :2].astype(np.float64)
    answer = load_pycolmap().estimate_and_refine_absolute_pose(xy, xyz, target_camera)
    if answer is None or answer["num_inliers"] < min_inliers:
        return None
    m = answer["cam_from_world"].matrix()
    return pose_from_world_to_camera(m[:, :3], m[:, 3])


# a long-range pair contradicts the chain when it turns a frame more than this from the chain's pose: above
# the chain's own drift (up to 20° on the rooftop walk, where 181 of 186 pairs removed at a 20° bound lay
# between 20 and 45°), below the look-alikes of a symmetric object (a quarter turn apart on the orbit)
CHAIN_CONTRADICTION_DEG = 45.0

# ... but such pairs stay when the full model, plausible at every step, turns between the two frames within
# this of the rotation the pair's own matches give: rooftop's right pairs 45-61° off the chain were
# 0.2-5.3° off the full model; fox's look-alike 31.3° (a full model that did not follow it). One that
# followed Beer.mp4's look-alikes (0.2-42°) broke steps, and is refused for them (pipeline.confirmed_full_model)
LONG_RANGE_CONFIRM_DEG = 10.0


def verify_long_range_pairs(database: Path, chains: Sequence, order: Sequence[str], window: int,
                            max_rotation_deg: float = CHAIN_CONTRADICTION_DEG, min_inliers: int = 15) -> dict:
    """Check every verified pair of frames more than ``window`` apart in ``order`` against the chain
    models (the pieces the near neighbours alone hold together): where both frames lie in one piece, the
    pair's matches place each frame by PnP on the chain points the other frame sees; a placement turned
    more than ``max_rotation_deg`` from the chain's pose contradicts the chain (:func:`contradicted_pairs`:
    the pairs to delete; ``database`` is only read). Only the orientation is compared: it is what a look-alike flips, and it stays well
    determined when the matched points are far away (the position then is not: true rooftop pairs
    placed 5-6 median steps off). Pairs the chain cannot place (too few of their matches see chain
    points) and pairs between pieces (what joins them) stay. Returns counts, the contradicted pairs and
    the unverifiable ones (``unverifiable_pairs``, names)."""
    pycolmap = load_pycolmap()
    position = {n: k for k, n in enumerate(order)}
    piece = {im.name: (c, im) for c, chain in enumerate(chains) for im in chain.images.values() if im.has_pose}
    checked, removed, unverifiable, between = 0, [], [], 0
    observed, keypoints = {}, {}  # name -> observed_point_ids, keypoints: each frame is in many pairs
    with pycolmap.Database.open(str(database)) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, geometries = db.read_two_view_geometries()
        for pair_id, geometry in zip(pair_ids, geometries):
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            na, nb = names[a], names[b]
            if na not in position or nb not in position or abs(position[na] - position[nb]) <= window:
                continue
            matches = np.asarray(geometry.inlier_matches)
            if len(matches) < min_inliers:
                continue
            if na not in piece or nb not in piece or piece[na][0] != piece[nb][0]:
                between += 1
                continue
            chain = chains[piece[na][0]]
            worst = None
            for src, dst, m in ((na, nb, matches), (nb, na, matches[:, ::-1])):
                target = piece[dst][1]
                if dst not in keypoints:
                    keypoints[dst] = np.asarray(db.read_keypoints(target.image_id))
                if src not in observed:
                    observed[src] = observed_point_ids(piece[src][1])
                placed = _pose_from_pair(chain, observed[src], chain.cameras[target.camera_id], keypoints[dst],
                                         m, min_inliers)
                if placed is None:
                    continue
                pose = camera_pose(target)
                diff = (rotation_error_deg(placed, pose), float(np.linalg.norm(placed.position - pose.position)))
                worst = diff if worst is None or diff[0] > worst[0] else worst
            if worst is None:  # kept: removing them cost the rooftop video 139 of its 302 frames
                unverifiable.append((na, nb))
                continue
            checked += 1
            if worst[0] > max_rotation_deg:
                removed.append({"pair": [na, nb], "rotation_deg": round(worst[0], 1),
                                "offset": round(worst[1], 4)})
    return {"window": window, "checked": checked, "contradicted": len(removed),
            "unverifiable_kept": len(unverifiable), "between_pieces_kept": between, "contradicted_pairs": removed,
            "unverifiable_pairs": unverifiable,
            "chain_pieces": [c.num_reg_images() for c in chains]}


def consecutive_overlap(database: Path, order: Sequence[str], min_inliers: int) -> float:
    """The fraction of consecutive images of ``order`` that match each other: near 1 for the frames of a
    walk or a ring of photos taken in order, low for an unordered collection. ``order``: 3 or more."""
    breaks = matched_stretches(database, order, min_inliers)[order[-1]]  # one more stretch at each
    return 1 - breaks / (len(order) - 1)


def matched_stretches(database: Path, order: Sequence[str], min_inliers: int) -> dict[str, int]:
    """name -> the stretch of ``order`` it belongs to: a new stretch starts wherever two consecutive
    images share no verified pair. The step bounds of a folder of photos hold within a stretch only
    (``reloc.label.sequence.linked_steps``)."""
    pairs = set(verified_name_pairs(database, min_inliers))
    stretch, out = 0, {order[0]: 0} if order else {}
    for a, b in pairwise(order):
        stretch += (a, b) not in pairs and (b, a) not in pairs
        out[b] = stretch
    return out


# a fold is a disagreement with every one of this many estimates of the pair's own rotation (RANSAC seeds
# 0, 1, ...): a pair that sees a plane decomposes its homography into two valid motions, and on the
# rooftop video 8 of 30 seeds gave the wrong one for frames 220 -> 221 (22-23° off; every estimate of the
# essential matrix agreed with the model to 0.4°), which refused the video
ROTATION_TRIES = 5


def neighbour_pairs(database: Path, rec, order: Sequence[str], min_inliers: int,
                    only: set[tuple[str, str]] | None = None):
    """For every two consecutive registered frames of ``order`` (of ``only``, if given) with
    ``min_inliers`` verified matches: ``(a, b, measure)``, where ``measure(seed)`` estimates the motion
    from camera a to camera b (cam_b_from_cam_a: rotation matrix, unit translation) from the pair's own
    matches alone (essential matrix, or the homography where the pair is planar or a pure rotation) with
    the model's calibrated cameras; None when no pose is found."""
    pairs = [p for p in consecutive_registered(rec, order) if only is None or p in only]
    return pair_measures(database, rec, pairs, min_inliers)


def consecutive_registered(rec, order: Sequence[str]) -> list[tuple[str, str]]:
    """Each two frames of ``order`` that ``rec`` registers, with no registered frame between them."""
    registered = [n for n in order if (im := rec.find_image_with_name(n)) is not None and im.has_pose]
    return list(pairwise(registered))


def pair_measures(database: Path, rec, pairs: Sequence[tuple[str, str]], min_inliers: int):
    """``(a, b, measure)`` as :func:`neighbour_pairs` gives, for any ``pairs`` of frames registered in
    ``rec`` with ``min_inliers`` verified matches (the others are skipped)."""
    pycolmap = load_pycolmap()
    last = {}  # the keypoints of the previous pair's frames: consecutive pairs share one
    with pycolmap.Database.open(str(database)) as db:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        for a, b in pairs:
            image_a, image_b = rec.find_image_with_name(a), rec.find_image_with_name(b)
            if image_a is None or image_b is None or not (image_a.has_pose and image_b.has_pose):
                continue
            if not db.exists_two_view_geometry(ids[a], ids[b]):
                continue
            matches = db.read_two_view_geometry(ids[a], ids[b]).inlier_matches
            if matches is None or len(matches) < min_inliers:
                continue
            xy = {n: last[n] if n in last else
                  np.ascontiguousarray(db.read_keypoints(ids[n])[:, :2], dtype=np.float64) for n in (a, b)}
            last = xy
            cameras = rec.cameras[image_a.camera_id], rec.cameras[image_b.camera_id]
            yield a, b, _motion_measure(cameras, xy[a], xy[b], np.ascontiguousarray(matches, dtype=np.uint32))


def _motion_measure(cameras, xy_a: np.ndarray, xy_b: np.ndarray, matches: np.ndarray):
    def measure(seed: int) -> tuple[np.ndarray, np.ndarray] | None:
        pycolmap = load_pycolmap()
        options = pycolmap.TwoViewGeometryOptions()
        options.ransac.random_seed = seed
        geometry = pycolmap.estimate_calibrated_two_view_geometry(cameras[0], xy_a, cameras[1], xy_b, matches,
                                                                  options)
        if (pycolmap.estimate_two_view_geometry_pose(cameras[0], xy_a, cameras[1], xy_b, geometry)
                and geometry.cam2_from_cam1 is not None):
            motion = geometry.cam2_from_cam1
            return motion.rotation.matrix(), np.asarray(motion.translation, dtype=np.float64)
        return None

    return measure


def _angle_deg(r: np.ndarray, s: np.ndarray) -> float:
    """The angle of the rotation between two rotation matrices."""
    return float(np.degrees(np.arccos(np.clip((np.trace(r.T @ s) - 1) / 2, -1.0, 1.0))))


def _direction_deg(u: np.ndarray, v: np.ndarray) -> float:
    """The angle between two directions; 180° when either has no length."""
    nu, nv = np.linalg.norm(u), np.linalg.norm(v)
    if nu == 0 or nv == 0:
        return 180.0
    return float(np.degrees(np.arccos(np.clip(np.dot(u, v) / (nu * nv), -1.0, 1.0))))


def model_motion(a: Pose, b: Pose) -> tuple[np.ndarray, np.ndarray]:
    """cam_b_from_cam_a of two camera poses (camera-to-world): rotation, translation."""
    return b.rotation.T @ a.rotation, b.rotation.T @ (a.position - b.position)


def disagreements_with_neighbours(database: Path, rec, order: Sequence[str], min_inliers: int,
                                  max_rotation_deg: float = 20.0, tries: int = ROTATION_TRIES) -> list[Step]:
    """Consecutive frames whose relative rotation in ``rec`` differs from the one their own matches give
    by more than ``max_rotation_deg`` in each of ``tries`` estimates: where a look-alike folded the
    trajectory onto itself. Every step of a complete fold can have a plausible size (a 70° turn where the
    truth has 19°), but not the neighbours' own rotation, which a pair of frames fixes even without
    parallax. (A chain model mapped from the neighbours alone was the referee before; on the rooftop walk
    it drifted by up to 20° and raised false alarms: docs/experiments.md.)"""
    position = {n: k for k, n in enumerate(order)}
    gaps = rotation_gaps(database, rec, consecutive_registered(rec, order), min_inliers, tries,
                         enough=max_rotation_deg)
    return [Step(a, b, position[b] - position[a], gap, 0.0, max_rotation_deg, float("inf"),
                 "differs from the rotation its own matches give by")
            for (a, b), gap in gaps.items() if gap > max_rotation_deg]


# a step is confirmed by its own matches when the model's motion between the two frames is the one the
# pair's matches give: rotation within this (true consecutive pairs of the temple ring <= 1.3°, fox
# <= 0.4°; a look-alike's fold >= 20°) ...
CONFIRM_ROTATION_DEG = 5.0
# ... and direction of travel within this (temple ring, fox <= 12°; a frame placed far off its path by
# far-away points moves in another direction). A pair that sees a plane or turns in place has no reliable
# direction (rooftop: p90 104°): its steps are then not confirmed, and the step bounds hold.
CONFIRM_DIRECTION_DEG = 20.0


def rotation_gaps(database: Path, rec, pairs: Sequence[tuple[str, str]], min_inliers: int,
                  tries: int = ROTATION_TRIES, enough: float = 0.0) -> dict[tuple[str, str], float]:
    """For each of ``pairs`` that ``rec`` registers both frames of: the angle between the model's
    relative rotation and the one the pair's own matches give (the smallest over ``tries`` estimates,
    stopping at the first within ``enough``); pairs with no estimate are left out."""
    poses = {im.name: camera_pose(im) for im in rec.images.values() if im.has_pose}
    out = {}
    for a, b, measure in pair_measures(database, rec, pairs, min_inliers):
        ours, _ = model_motion(poses[a], poses[b])
        for seed in range(tries):
            measured = measure(seed)
            if measured is not None:
                angle = _angle_deg(ours, measured[0])
                out[a, b] = min(out.get((a, b), angle), angle)
                if out[a, b] <= enough:
                    break
    return out


def confirmed_steps(database: Path, rec, order: Sequence[str], steps: Sequence[Step], min_inliers: int,
                    tries: int = ROTATION_TRIES) -> set[tuple[str, str]]:
    """The ``steps`` (between consecutive registered frames of ``order``) whose motion in ``rec`` agrees
    with one of ``tries`` estimates from the two frames' own matches: the photos of a ring may turn 46-61°
    between two names in a row (the Middlebury temple ring), far beyond a walking camera's steps, and
    such a step is real when the two photos' matches say so."""
    wanted = {(s.first, s.second) for s in steps}
    if not wanted:
        return set()
    poses = {n: p for _, n, p in ordered_poses(rec, order)}
    out = set()
    for a, b, measure in neighbour_pairs(database, rec, order, min_inliers, only=wanted):
        rotation, translation = model_motion(poses[a], poses[b])
        for seed in range(tries):
            measured = measure(seed)
            if (measured is not None and _angle_deg(rotation, measured[0]) <= CONFIRM_ROTATION_DEG
                    and _direction_deg(translation, measured[1]) <= CONFIRM_DIRECTION_DEG):
                out.add((a, b))
                break
    return out


def contradicted_pairs(verdict: dict) -> list[tuple[str, str]]:
    """The pairs (image names) a verdict of :func:`verify_long_range_pairs` found contradicted: to delete
    from the database before mapping (``database.delete_pairs``)."""
    return [tuple(r["pair"]) for r in verdict["contradicted_pairs"]]
