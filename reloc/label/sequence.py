"""What a video's time order says about its poses: consecutive frames are close in position and
orientation. ``reloc.label`` uses it three ways on time-ordered input:

    chain model (pairs of frames <= window apart) ──verify_long_range_pairs──► loop closures and other
        long-range pairs whose relative pose contradicts the chain are removed from the database
    mapped model ──reject_jumps──► frames that jump away from their neighbours are deregistered
        (then grown back from their neighbours by ``reloc.label.sfm.mapping.register_missing``)
    mapped model ──stretched_runs──► a long run of frames moving uniformly faster than the walk: a
        stretch of forward motion that global mapping scaled on its own; deregistered and grown back
    mapped model ──disagreements_with_neighbours──► consecutive frames whose relative rotation
        contradicts the one their own matches give: a fold (then mapped again, see ``reloc.label``)
    final model ──implausible_steps──► every consecutive step still too large: reported, and the
        dataset is refused unless the user allows it

Repetitive texture and symmetric objects make two far-apart frames look alike; a wrong long-range match
then wins against the correct neighbours and flips a piece of the trajectory. Neighbours in time rarely
lie, so they are the referee.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from itertools import pairwise
from pathlib import Path

import numpy as np

from reloc.colmap import camera_pose, load_pycolmap
from reloc.geometry import Pose, pose_from_world_to_camera, quat_to_rotvec, rotation_error_deg, rotmat_to_quat
from reloc.label.sfm.match import verified_name_pairs

# a step may always turn this much: rooftop's fastest real pan is 37° between consecutive frames (5.4 x
# its median); the flips of look-alike matches are 90-180°
MAX_ROTATION_STEP_DEG = 60.0
STEP_FACTOR = 4.0  # ...or this many times the sequence's median step
MAX_GAP_CREDIT = 3  # a link over skipped frames is allowed at most this many frames' worth of motion


@dataclass
class Step:
    """A move between two registered frames adjacent in time that a hand-held camera cannot make."""

    first: str
    second: str
    frames_apart: int
    rotation_deg: float
    distance: float
    rotation_bound_deg: float
    distance_bound: float
    turn_words: str = "turns"

    def describe(self) -> str:
        what = []
        if self.rotation_deg > self.rotation_bound_deg:
            what.append(f"{self.turn_words} {self.rotation_deg:.0f}° (bound {self.rotation_bound_deg:.0f}°)")
        if self.distance > self.distance_bound:
            what.append(f"moves {self.distance:.3g} (bound {self.distance_bound:.3g})")
        return f"{self.first} -> {self.second}: " + " and ".join(what)


# ----------------------------------------------------------------------------- the chain model
def chain_database(database: Path, path: Path, order: Sequence[str], window: int) -> Path:
    """A copy of ``database`` that keeps only the verified pairs of frames at most ``window`` apart in
    ``order``: what the video's neighbours alone say. Mapping it gives the chain model."""
    shutil.copy(database, path)
    position = {n: k for k, n in enumerate(order)}
    pycolmap = load_pycolmap()
    with pycolmap.Database.open(str(path)) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, _ = db.read_two_view_geometry_num_inliers()
        for pair_id in pair_ids:
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            if abs(position.get(names[a], -10**9) - position.get(names[b], 10**9)) > window:
                db.delete_two_view_geometry(a, b)
    return Path(path)


def without_pairs(database: Path, path: Path, pairs: Sequence[tuple[str, str]]) -> Path:
    """A copy of ``database`` without the two-view geometries of ``pairs`` (image names)."""
    shutil.copy(database, path)
    with load_pycolmap().Database.open(str(path)) as db:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        for a, b in pairs:
            if db.exists_two_view_geometry(ids[a], ids[b]):
                db.delete_two_view_geometry(ids[a], ids[b])
    return Path(path)


def _observed_points(image) -> np.ndarray:
    """Per keypoint of a registered image, the id of the 3D point it observes (-1: none)."""
    return np.array([p.point3D_id if p.has_point3D() else -1 for p in image.points2D], dtype=np.int64)


def _pose_from_pair(chain, source, target_camera, keypoints: np.ndarray, matches: np.ndarray,
                    min_inliers: int) -> Pose | None:
    """The target frame's pose in the chain model from one pair's matches: the target keypoints matched
    to source keypoints that observe chain points, by PnP. None when too few support it."""
    observed = _observed_points(source)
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


def verify_long_range_pairs(database: Path, chains: Sequence, order: Sequence[str], window: int,
                            max_rotation_deg: float = CHAIN_CONTRADICTION_DEG, min_inliers: int = 15) -> dict:
    """Check every verified pair of frames more than ``window`` apart in ``order`` against the chain
    models (the pieces the near neighbours alone hold together): where both frames lie in one piece, the
    pair's matches place each frame by PnP on the chain points the other frame sees; a placement turned
    more than ``max_rotation_deg`` from the chain's pose contradicts the chain, and the pair is deleted
    from ``database``. Only the orientation is compared: it is what a look-alike flips, and it stays well
    determined when the matched points are far away (the position then is not: true rooftop pairs
    placed 5-6 median steps off). Pairs the chain cannot place (too few of their matches see chain
    points) and pairs between pieces (what joins them) are kept. Returns counts, the deleted pairs and
    the unverifiable ones (``unverifiable_pairs``, names)."""
    pycolmap = load_pycolmap()
    position = {n: k for k, n in enumerate(order)}
    piece = {im.name: (c, im) for c, chain in enumerate(chains) for im in chain.images.values() if im.has_pose}
    checked, removed, unverifiable, between = 0, [], [], 0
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
                keypoints = np.asarray(db.read_keypoints(target.image_id))
                placed = _pose_from_pair(chain, piece[src][1], chain.cameras[target.camera_id], keypoints, m,
                                         min_inliers)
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
                db.delete_two_view_geometry(a, b)
                removed.append({"pair": [na, nb], "rotation_deg": round(worst[0], 1),
                                "offset": round(worst[1], 4)})
    return {"window": window, "checked": checked, "contradicted": len(removed),
            "unverifiable_kept": len(unverifiable), "between_pieces_kept": between, "removed_pairs": removed,
            "unverifiable_pairs": unverifiable,
            "chain_pieces": [c.num_reg_images() for c in chains]}


def consecutive_overlap(database: Path, order: Sequence[str], min_inliers: int) -> float:
    """The fraction of consecutive images of ``order`` that match each other: near 1 for the frames of a
    walk or a ring of photos taken in order, low for an unordered collection. ``order``: 3 or more."""
    pairs = set(verified_name_pairs(database, min_inliers))
    return sum((a, b) in pairs or (b, a) in pairs for a, b in pairwise(order)) / (len(order) - 1)


def neighbour_rotations(database: Path, rec, order: Sequence[str], min_inliers: int) -> dict:
    """(a, b) -> rotation from camera a to camera b (cam_b_from_cam_a) of every two consecutive
    registered frames of ``order``, from their own verified matches alone (essential matrix, or the
    homography where the pair is planar or a pure rotation) with the model's calibrated cameras."""
    pycolmap = load_pycolmap()
    ordered = [(n, rec.find_image_with_name(n)) for n in order]
    ordered = [(n, im) for n, im in ordered if im is not None and im.has_pose]
    out, last = {}, {}  # last: the keypoints of the previous pair's second frame, this pair's first
    with pycolmap.Database.open(str(database)) as db:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        for (a, image_a), (b, image_b) in pairwise(ordered):
            if not db.exists_two_view_geometry(ids[a], ids[b]):
                continue
            matches = db.read_two_view_geometry(ids[a], ids[b]).inlier_matches
            if matches is None or len(matches) < min_inliers:
                continue
            xy_a, xy_b = (last[n] if n in last else
                          np.ascontiguousarray(db.read_keypoints(ids[n])[:, :2], dtype=np.float64)
                          for n in (a, b))
            last = {b: xy_b}
            camera_a, camera_b = rec.cameras[image_a.camera_id], rec.cameras[image_b.camera_id]
            geometry = pycolmap.estimate_calibrated_two_view_geometry(
                camera_a, xy_a, camera_b, xy_b, np.ascontiguousarray(matches, dtype=np.uint32))
            if (pycolmap.estimate_two_view_geometry_pose(camera_a, xy_a, camera_b, xy_b, geometry)
                    and geometry.cam2_from_cam1 is not None):
                out[(a, b)] = geometry.cam2_from_cam1.rotation.matrix()
    return out


def disagreements_with_neighbours(database: Path, rec, order: Sequence[str], min_inliers: int,
                                  max_rotation_deg: float = 20.0) -> list[Step]:
    """Consecutive frames whose relative rotation in ``rec`` differs from the one their own matches give
    by more than ``max_rotation_deg``: where a look-alike folded the trajectory onto itself. Every step of
    a complete fold can have a plausible size (a 70° turn where the truth has 19°), but not the
    neighbours' own rotation, which a pair of frames fixes even without parallax. (A chain model mapped
    from the neighbours alone was the referee before; on the rooftop walk it drifted by up to 20° and
    raised false alarms: docs/experiments.md.)"""
    poses = {n: p for _, n, p in _ordered_poses(rec, order)}
    position = {n: k for k, n in enumerate(order)}
    out = []
    for (a, b), measured in neighbour_rotations(database, rec, order, min_inliers).items():
        ours = poses[b].rotation.T @ poses[a].rotation  # cam_b_from_cam_a of the model
        cos = (np.trace(ours.T @ measured) - 1) / 2
        diff = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
        if diff > max_rotation_deg:
            out.append(Step(a, b, position[b] - position[a], diff, 0.0, max_rotation_deg, float("inf"),
                            "differs from the rotation its own matches give by"))
    return out


# ----------------------------------------------------------------------------- plausible motion
def _ordered_poses(rec, order: Sequence[str]) -> list[tuple[int, str, Pose]]:
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    return [(k, n, camera_pose(by_name[n])) for k, n in enumerate(order) if n in by_name]


def steps_per_frame(poses: Sequence[Pose], numbers: Sequence[int]) -> np.ndarray:
    """The distance between consecutive poses, per frame of the gap between their numbers."""
    return np.array([np.linalg.norm(b.position - a.position) for a, b in pairwise(poses)]) / np.diff(numbers)


def median_step(poses: Sequence[Pose], numbers: Sequence[int]) -> tuple[float, float]:
    """Median distance and rotation (degrees) per frame of the sequence; the distance floored so that a
    camera that mostly stands still still gets a bound."""
    d = steps_per_frame(poses, numbers)
    r = np.array([rotation_error_deg(a, b) for a, b in pairwise(poses)]) / np.diff(numbers)
    centres = np.array([p.position for p in poses])
    spread = np.median(np.linalg.norm(centres - np.median(centres, axis=0), axis=1))
    return max(float(np.median(d)), 1e-3 * float(spread)), float(np.median(r))


def step_bounds(speed: float, turn_rate: float, gap: int, factor: float = STEP_FACTOR) -> tuple[float, float]:
    """The largest plausible (distance, rotation in degrees) over ``gap`` frames."""
    credit = min(gap, MAX_GAP_CREDIT)
    return factor * speed * credit, max(MAX_ROTATION_STEP_DEG, factor * turn_rate * credit)


def implausible_steps(rec, order: Sequence[str], factor: float = STEP_FACTOR) -> list[Step]:
    """Every step between consecutive registered frames of ``order`` in the reconstruction ``rec`` that
    a hand-held camera cannot make (:func:`steps_beyond_bounds`)."""
    return steps_beyond_bounds(_ordered_poses(rec, order), factor)


def steps_beyond_bounds(ordered: Sequence[tuple[int, str, Pose]], factor: float = STEP_FACTOR) -> list[Step]:
    """``ordered``: (frame number, name, pose) in time order. The steps that move or turn more than
    ``factor`` times the sequence's typical motion (or turn more than MAX_ROTATION_STEP_DEG)."""
    if len(ordered) < 3:
        return []
    numbers, _, poses = zip(*ordered)
    speed, turn = median_step(poses, numbers)
    steps = []
    for (ka, na, pa), (kb, nb, pb) in pairwise(ordered):
        max_d, max_r = step_bounds(speed, turn, kb - ka, factor)
        d, r = float(np.linalg.norm(pb.position - pa.position)), rotation_error_deg(pa, pb)
        if d > max_d or r > max_r:
            steps.append(Step(na, nb, kb - ka, r, d, max_r, max_d))
    return steps + turn_reversals(ordered, turn, factor)


def turn_reversals(ordered: Sequence[tuple[int, str, Pose]], turn_rate: float,
                   factor: float = STEP_FACTOR) -> list[Step]:
    """Steps where the camera's turn changes abruptly from the previous step's: each step of a look-alike
    fold can have a plausible size (a 52° turn one way on an orbit that turns 38° the other way a
    keyframe), but a hand-held camera does not reverse a fast turn within one frame. The change is
    the difference of the two steps' rotation vectors (world frame), bounded like a step."""
    def turn_vector(a: Pose, b: Pose) -> np.ndarray:
        return np.degrees(quat_to_rotvec(rotmat_to_quat(b.rotation @ a.rotation.T)))

    out = []
    for (ka, _, pa), (kb, nb, pb), (kc, nc, pc) in zip(ordered, ordered[1:], ordered[2:]):
        if kb - ka != 1 or kc - kb != 1:  # only across frames registered in a row
            continue
        change = float(np.linalg.norm(turn_vector(pb, pc) - turn_vector(pa, pb)))
        bound = max(MAX_ROTATION_STEP_DEG, factor * turn_rate)
        if change > bound:
            out.append(Step(nb, nc, 1, change, 0.0, bound, float("inf"), "changes its turn by"))
    return out


def consistent_chain(poses: Sequence[Pose], numbers: Sequence[int], speed: float, turn_rate: float,
                     factor: float = STEP_FACTOR, window: int = 60) -> list[int]:
    """Indices of the longest chain of frames, in order, along which every link is a plausible step
    (:func:`step_bounds`). Dynamic programming over the ``window`` previous frames, so a frame may be
    skipped; the gap credit is capped so that a piece of the video placed far away cannot be joined to
    the rest by skipping the few frames in between (rooftop: the first stairs, 12 units off, joined over
    3 frames)."""
    n = len(poses)
    length, previous = np.ones(n, int), np.full(n, -1)
    for j in range(n):
        for i in range(max(0, j - window), j):
            if length[i] + 1 <= length[j]:
                continue
            max_d, max_r = step_bounds(speed, turn_rate, numbers[j] - numbers[i], factor)
            if (np.linalg.norm(poses[j].position - poses[i].position) <= max_d
                    and rotation_error_deg(poses[i], poses[j]) <= max_r):
                length[j], previous[j] = length[i] + 1, i
    chain, j = [], int(np.argmax(length)) if n else -1
    while j >= 0:
        chain.append(j)
        j = int(previous[j])
    return chain[::-1]


def off_the_path(poses: Sequence[Pose], numbers: Sequence[int], keep: set[int], speed: float,
                 max_offset: float = 2.5) -> list[int]:
    """Kept frames whose centre lies more than ``max_offset`` median steps from the midpoint of their two
    direct neighbours: a single misplaced frame, too close for the step test (a hand-held camera cannot
    leave its path and come back within two frames; a sharp turn at full speed gives about 0.7 steps)."""
    out = []
    for k in range(1, len(poses) - 1):
        if {k - 1, k, k + 1} <= keep and numbers[k + 1] - numbers[k - 1] == 2:
            midpoint = (poses[k - 1].position + poses[k + 1].position) / 2
            if np.linalg.norm(poses[k].position - midpoint) > max_offset * speed:
                out.append(k)
    return out


def reject_jumps(rec, order: Sequence[str], factor: float = STEP_FACTOR) -> dict[str, str]:
    """Deregister the frames of one video that jump away from their neighbours in time: keep the longest
    chain of plausible steps, and drop single frames off the path. A frame that sees only far-away
    points (a pan across a skyline) can be registered with the right rotation and a position many steps
    off, and a frame matched to a look-alike place (a symmetric object seen from the other side) with a
    flipped orientation. Returns {name: reason} for the frames removed."""
    ordered = _ordered_poses(rec, order)
    if len(ordered) < 3:
        return {}
    numbers, names, poses = zip(*ordered)
    speed, turn = median_step(poses, numbers)
    keep = set(consistent_chain(poses, numbers, speed, turn, factor))
    keep -= set(off_the_path(poses, numbers, keep, speed))
    rejected = {name: ("pose rejected: it jumps or turns away from the neighbouring frames (registered "
                       "from far-away points or from a look-alike place)")
                for k, name in enumerate(names) if k not in keep}
    deregister(rec, list(rejected))
    return rejected


STRETCH_SPEED = 1.5  # a run moving this many times the sequence's median speed (smoothed over 5 steps) ...
STRETCH_MIN_STEPS = 10  # ... for this many steps is a stretch; the rooftop walk's real fast runs last <= 5


def stretched_runs(rec, order: Sequence[str], speed: float = STRETCH_SPEED,
                   min_steps: int = STRETCH_MIN_STEPS) -> list[tuple[list[str], float]]:
    """Runs of consecutive registered frames of one video whose steps (running median over 5) are all at
    least ``speed`` times the sequence's median step, for ``min_steps`` steps or more: (names, the run's
    median speed ratio). Translation averaging fixes the scale of collinear forward motion only through the
    points it shares with the rest; rooftop's first stairs came out 1.7-4.5x too long for 3 seeds of 3
    (12-82 % of the extent off) with a reprojection error as low as the right model's
    (docs/experiments.md)."""
    return runs_faster_than_the_walk(_ordered_poses(rec, order), speed, min_steps)


def runs_faster_than_the_walk(ordered: Sequence[tuple[int, str, Pose]], speed: float = STRETCH_SPEED,
                              min_steps: int = STRETCH_MIN_STEPS) -> list[tuple[list[str], float]]:
    """:func:`stretched_runs` of (frame number, name, pose) in time order."""
    if len(ordered) < min_steps + 2:
        return []
    numbers, names, poses = zip(*ordered)
    steps = steps_per_frame(poses, numbers)
    ratio = steps / max(float(np.median(steps)), 1e-12)
    smooth = np.median(np.lib.stride_tricks.sliding_window_view(np.pad(ratio, 2, mode="edge"), 5), axis=1)
    runs, start = [], None
    for k, fast in enumerate(list(smooth >= speed) + [False]):
        if fast and start is None:
            start = k
        elif not fast and start is not None:
            if k - start >= min_steps:  # steps start..k-1 join frames start..k
                runs.append((list(names[start:k + 1]), float(np.median(ratio[start:k]))))
            start = None
    return runs


def deregister(rec, names: Sequence[str]) -> None:
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    for name in names:
        if name in by_name:
            rec.deregister_frame(by_name[name].frame_id)


def steps_report(steps: Sequence[Step]) -> list[dict]:
    return [{"frames": [s.first, s.second], "what": s.describe()} | {
        k: round(v, 4) for k, v in asdict(s).items() if isinstance(v, float) and np.isfinite(v)} for s in steps]
