"""What a video's time order says about its poses alone: consecutive frames are close in position and
orientation. ``reloc.label`` uses it on time-ordered input:

    mapped model ──reject_jumps──► frames that jump away from their neighbours are deregistered
        (then grown back from their neighbours by ``reloc.label.sfm.mapping.register_missing``)
    mapped model ──stretched_runs──► a long run of frames moving uniformly faster than the walk: a
        stretch of forward motion that global mapping scaled on its own; deregistered and grown back
    final model ──implausible_steps──► every consecutive step still too large: reported, and the
        dataset is refused unless the user allows it

No database, no matches: the checks that compare a model with what the frames' matches say are
``reloc.label.neighbours``.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from collections.abc import Set as AbstractSet
from dataclasses import asdict, dataclass
from itertools import pairwise
from pathlib import Path

import numpy as np

from reloc.colmap import camera_pose
from reloc.geometry import Pose, quat_to_rotvec, rotation_error_deg, rotmat_to_quat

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
    frames_apart: float  # in keyframe periods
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


# ----------------------------------------------------------------------------- plausible motion
def ordered_poses(rec, order: Sequence[str], times: Mapping[str, float] | None = None
                  ) -> list[tuple[float, str, Pose]]:
    """(time, name, pose) of the registered frames of ``order``. Time is counted in keyframe periods:
    the position in ``order`` unless ``times`` gives it (a densified stretch has frames between them)."""
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    return [(times[n] if times else k, n, camera_pose(by_name[n])) for k, n in enumerate(order)
            if n in by_name]


def steps_per_frame(poses: Sequence[Pose], numbers: Sequence[float]) -> np.ndarray:
    """The distance between consecutive poses, per frame of the gap between their numbers."""
    return np.array([np.linalg.norm(b.position - a.position) for a, b in pairwise(poses)]) / np.diff(numbers)


def median_step(poses: Sequence[Pose], numbers: Sequence[float],
                linked: Sequence[bool] | None = None) -> tuple[float, float]:
    """Median distance and rotation (degrees) per frame of the sequence (over the ``linked`` steps only,
    when given); the distance floored so that a camera that mostly stands still still gets a bound."""
    d = steps_per_frame(poses, numbers)
    r = np.array([rotation_error_deg(a, b) for a, b in pairwise(poses)]) / np.diff(numbers)
    if linked is not None and any(linked):
        d, r = d[np.asarray(linked)], r[np.asarray(linked)]
    centres = np.array([p.position for p in poses])
    spread = np.median(np.linalg.norm(centres - np.median(centres, axis=0), axis=1))
    return max(float(np.median(d)), 1e-3 * float(spread)), float(np.median(r))


def step_bounds(speed: float, turn_rate: float, gap: float, factor: float = STEP_FACTOR,
                rows_apart: int | None = None) -> tuple[float, float]:
    """The largest plausible (distance, rotation in degrees) over ``gap`` keyframe periods. The credit for
    the gap is capped at MAX_GAP_CREDIT periods where frames of the input lie between the two (left
    unregistered, or out of the chain); between neighbouring frames of the input (``rows_apart`` 1) it is
    the whole gap: a folder whose numbering skips photos (fox: 0054 -> 0068) had no frames there."""
    credit = gap if rows_apart == 1 else min(gap, MAX_GAP_CREDIT)
    return factor * speed * credit, max(MAX_ROTATION_STEP_DEG, factor * turn_rate * credit)


def implausible_steps(rec, order: Sequence[str], factor: float = STEP_FACTOR,
                      times: Mapping[str, float] | None = None,
                      stretches: Mapping[str, int] | None = None,
                      confirmed: AbstractSet[tuple[str, str]] = frozenset()) -> list[Step]:
    """Every step between consecutive registered frames of ``order`` in the reconstruction ``rec`` that
    a hand-held camera cannot make (:func:`steps_beyond_bounds`)."""
    rows = {n: k for k, n in enumerate(order)}
    return steps_beyond_bounds(ordered_poses(rec, order, times), factor, rows, stretches, confirmed)


def linked_steps(names: Sequence[str], stretches: Mapping[str, int] | None) -> list[bool]:
    """For each step between consecutive ``names``: whether the time order bounds it. Photos of an image
    folder are bounded only within a stretch whose neighbours match (``stretches``: name -> stretch,
    ``reloc.label.neighbours.matched_stretches``): two photos in name order that share no match may be
    anywhere (the Middlebury temple ring turns 46-164° at each of its five unmatched steps); a video's
    frames are all bounded (None)."""
    if stretches is None:
        return [True] * max(0, len(names) - 1)
    return [stretches[a] == stretches[b] for a, b in pairwise(names)]


def steps_beyond_bounds(ordered: Sequence[tuple[float, str, Pose]], factor: float = STEP_FACTOR,
                        rows: Mapping[str, int] | None = None,
                        stretches: Mapping[str, int] | None = None,
                        confirmed: AbstractSet[tuple[str, str]] = frozenset()) -> list[Step]:
    """``ordered``: (time, name, pose) in time order; ``rows``: each name's position in the input (default:
    its time); ``stretches``: see :func:`linked_steps`; ``confirmed``: steps (name pairs) the frames' own
    matches confirm (``reloc.label.neighbours.confirmed_steps``), never implausible. The steps that move
    or turn more than ``factor`` times the sequence's typical motion (or turn more than
    MAX_ROTATION_STEP_DEG)."""
    if len(ordered) < 3:
        return []
    numbers, names, poses = zip(*ordered)
    linked = linked_steps(names, stretches)
    speed, turn = median_step(poses, numbers, linked)
    steps = []
    for ((ka, na, pa), (kb, nb, pb)), bounded in zip(pairwise(ordered), linked):
        if not bounded or (na, nb) in confirmed:
            continue
        rows_apart = rows[nb] - rows[na] if rows else None
        max_d, max_r = step_bounds(speed, turn, kb - ka, factor, rows_apart)
        d, r = float(np.linalg.norm(pb.position - pa.position)), rotation_error_deg(pa, pb)
        if d > max_d or r > max_r:
            steps.append(Step(na, nb, kb - ka, r, d, max_r, max_d))
    reversals = turn_reversals(ordered, turn, factor, linked)
    return steps + [s for s in reversals if (s.first, s.second) not in confirmed]


def turn_reversals(ordered: Sequence[tuple[float, str, Pose]], turn_rate: float,
                   factor: float = STEP_FACTOR, linked: Sequence[bool] | None = None) -> list[Step]:
    """Steps where the camera's turn changes abruptly from the previous step's: each step of a look-alike
    fold can have a plausible size (a 52° turn one way on an orbit that turns 38° the other way a
    keyframe), but a hand-held camera does not reverse a fast turn within one frame. The change is
    the difference of the two steps' rotation vectors (world frame), bounded like a step."""
    def turn_vector(a: Pose, b: Pose) -> np.ndarray:
        return np.degrees(quat_to_rotvec(rotmat_to_quat(b.rotation @ a.rotation.T)))

    out = []
    linked = linked if linked is not None else [True] * max(0, len(ordered) - 1)
    for k, ((ka, _, pa), (kb, nb, pb), (kc, nc, pc)) in enumerate(zip(ordered, ordered[1:], ordered[2:])):
        if not (0 < kb - ka <= 1 and 0 < kc - kb <= 1 and linked[k] and linked[k + 1]):
            continue  # only across frames registered in a row, within a stretch
        change = float(np.linalg.norm(turn_vector(pb, pc) - turn_vector(pa, pb)))
        bound = max(MAX_ROTATION_STEP_DEG, factor * turn_rate)
        if change > bound:
            out.append(Step(nb, nc, 1, change, 0.0, bound, float("inf"), "changes its turn by"))
    return out


def consistent_chain(poses: Sequence[Pose], numbers: Sequence[float], speed: float, turn_rate: float,
                     factor: float = STEP_FACTOR, window: int = 60,
                     rows: Sequence[int] | None = None, stretch: Sequence[int] | None = None,
                     confirmed: AbstractSet[int] = frozenset()) -> list[int]:
    """Indices of the longest chain of frames, in order, along which every link is a plausible step
    (:func:`step_bounds`). Dynamic programming over the ``window`` previous frames, so a frame may be
    skipped; the gap credit is capped so that a piece of the video placed far away cannot be joined to
    the rest by skipping the few frames in between (rooftop: the first stairs, 12 units off, joined over
    3 frames). ``confirmed``: frames whose step from the frame before them is confirmed by their matches
    (always a link)."""
    n = len(poses)
    length, previous = np.ones(n, int), np.full(n, -1)
    for j in range(n):
        for i in range(max(0, j - window), j):
            if length[i] + 1 <= length[j]:
                continue
            if (stretch is not None and stretch[i] != stretch[j]) or (i == j - 1 and j in confirmed):
                length[j], previous[j] = length[i] + 1, i  # unbounded between stretches; confirmed
                continue
            rows_apart = rows[j] - rows[i] if rows is not None else None
            max_d, max_r = step_bounds(speed, turn_rate, numbers[j] - numbers[i], factor, rows_apart)
            if (np.linalg.norm(poses[j].position - poses[i].position) <= max_d
                    and rotation_error_deg(poses[i], poses[j]) <= max_r):
                length[j], previous[j] = length[i] + 1, i
    chain, j = [], int(np.argmax(length)) if n else -1
    while j >= 0:
        chain.append(j)
        j = int(previous[j])
    return chain[::-1]


def off_the_path(poses: Sequence[Pose], numbers: Sequence[float], keep: set[int], speed: float,
                 max_offset: float = 2.5, stretch: Sequence[int] | None = None,
                 confirmed: AbstractSet[int] = frozenset()) -> list[int]:
    """Kept frames whose centre lies more than ``max_offset`` median steps from the midpoint of their two
    direct neighbours: a single misplaced frame, too close for the step test (a hand-held camera cannot
    leave its path and come back within two frames; a sharp turn at full speed gives about 0.7 steps).
    A frame whose steps from and to its neighbours are both ``confirmed`` (see :func:`consistent_chain`)
    stays."""
    out = []
    for k in range(1, len(poses) - 1):
        same = stretch is None or stretch[k - 1] == stretch[k] == stretch[k + 1]
        if same and not {k, k + 1} <= confirmed and {k - 1, k, k + 1} <= keep and numbers[k + 1] - numbers[k - 1] <= 2:
            midpoint = (poses[k - 1].position + poses[k + 1].position) / 2
            if np.linalg.norm(poses[k].position - midpoint) > max_offset * speed:
                out.append(k)
    return out


def reject_jumps(rec, order: Sequence[str], factor: float = STEP_FACTOR,
                 times: Mapping[str, float] | None = None,
                 stretches: Mapping[str, int] | None = None,
                 confirmed: AbstractSet[tuple[str, str]] = frozenset()) -> dict[str, str]:
    """Deregister the frames of one video that jump away from their neighbours in time: keep the longest
    chain of plausible steps, and drop single frames off the path. A frame that sees only far-away
    points (a pan across a skyline) can be registered with the right rotation and a position many steps
    off, and a frame matched to a look-alike place (a symmetric object seen from the other side) with a
    flipped orientation. ``confirmed``: steps (name pairs) the frames' own matches confirm. Returns
    {name: reason} for the frames removed."""
    ordered = ordered_poses(rec, order, times)
    if len(ordered) < 3:
        return {}
    numbers, names, poses = zip(*ordered)
    speed, turn = median_step(poses, numbers, linked_steps(names, stretches))
    row = {n: k for k, n in enumerate(order)}
    stretch = [stretches[n] for n in names] if stretches is not None else None
    linked_by_matches = {k for k in range(1, len(names)) if (names[k - 1], names[k]) in confirmed}
    keep = set(consistent_chain(poses, numbers, speed, turn, factor, rows=[row[n] for n in names],
                                stretch=stretch, confirmed=linked_by_matches))
    keep -= set(off_the_path(poses, numbers, keep, speed, stretch=stretch, confirmed=linked_by_matches))
    rejected = {name: ("pose rejected: it jumps or turns away from the neighbouring frames (registered "
                       "from far-away points or from a look-alike place)")
                for k, name in enumerate(names) if k not in keep}
    deregister(rec, list(rejected))
    return rejected


STRETCH_SPEED = 1.5  # a run moving this many times the sequence's median speed (smoothed over 5 steps) ...
STRETCH_MIN_STEPS = 10  # ... for this many steps is a stretch; the rooftop walk's real fast runs last <= 5


def stretched_runs(rec, order: Sequence[str], speed: float = STRETCH_SPEED,
                   min_steps: int = STRETCH_MIN_STEPS, times: Mapping[str, float] | None = None,
                   stretches: Mapping[str, int] | None = None) -> list[tuple[list[str], float]]:
    """Runs of consecutive registered frames of one video whose steps (running median over 5) are all at
    least ``speed`` times the sequence's median step, for ``min_steps`` steps or more: (names, the run's
    median speed ratio). Translation averaging fixes the scale of collinear forward motion only through the
    points it shares with the rest; rooftop's first stairs came out 1.7-4.5x too long for 3 seeds of 3
    (12-82 % of the extent off) with a reprojection error as low as the right model's
    (docs/experiments.md)."""
    return runs_faster_than_the_walk(ordered_poses(rec, order, times), speed, min_steps, stretches)


def runs_faster_than_the_walk(ordered: Sequence[tuple[float, str, Pose]], speed: float = STRETCH_SPEED,
                              min_steps: int = STRETCH_MIN_STEPS,
                              stretches: Mapping[str, int] | None = None) -> list[tuple[list[str], float]]:
    """:func:`stretched_runs` of (frame number, name, pose) in time order; a step between two stretches
    (:func:`linked_steps`) ends a run."""
    if len(ordered) < min_steps + 2:
        return []
    numbers, names, poses = zip(*ordered)
    linked = np.array(linked_steps(names, stretches))
    steps = steps_per_frame(poses, numbers)
    ratio = steps / max(float(np.median(steps[linked] if linked.any() else steps)), 1e-12)
    ratio[~linked] = 0.0
    smooth = np.median(np.lib.stride_tricks.sliding_window_view(np.pad(ratio, 2, mode="edge"), 5), axis=1)
    smooth[~linked] = 0.0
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


def folder_times(names: Sequence[str]) -> dict[str, float] | None:
    """Times (in typical gaps) of an image folder's photos from the last number in each name, when these
    rise in name order: a folder that skips numbers (frames left out of a video) has longer gaps there.
    None when the names carry no such numbers (then the position in name order is the time)."""
    numbers = []
    for name in names:
        found = re.findall(r"\d+", Path(name).stem)
        if not found:
            return None
        numbers.append(int(found[-1]))
    gaps = np.diff(numbers)
    if len(numbers) < 3 or (gaps <= 0).any():
        return None
    unit = float(np.median(gaps))
    return {n: (k - numbers[0]) / unit for n, k in zip(names, numbers)}
