"""Hard synthetic inputs for ``reloc.label``: an orbit around a four-fold symmetric object on a tiled floor.

The classic failure of structure from motion on repetitive texture and symmetric objects: neighbouring
views match well, but everything near the camera (stacked boxes with four identical sides, a floor of
repeated tiles laid out four-fold symmetrically) is unchanged by a quarter turn about the object's
vertical axis. Views 90 degrees apart around the orbit then look nearly the same and are matched as if
they overlapped; accepting those matches folds the orbit onto itself. Only the far walls, a band above
the horizon, differ: they keep the truth identifiable from the images (a set of stills of a perfectly
symmetric scene could not tell the quarters apart at all).

    build_orbit_scene()                    symmetric_part() (the boxes on the tiled floor) + far_walls()
    orbit_poses(n, radius, height, ...)    a hand-held orbit around the object, looking at it
    write_orbit_video(path, n_frames, ...) the orbit rendered to an H.264 video; truth per video frame
    write_ring_of_stills(folder, n, ...)   photos taken walking once around the object, irregularly spaced

Rendering, camera and texture helpers come from ``reloc.synthetic.scene``. World: metres, z up, the object's axis
is the z axis; cameras in OpenCV axes (x right, y down, z forward).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from reloc.geometry import Pose
from reloc.synthetic import scene as synth

PIXELS_PER_METRE = 96  # twice the demo's: the orbit is rendered larger and seen closer
BOXES = ((0.6, 0.0, 0.8, 40), (0.4, 0.8, 1.4, 41))  # (half width, bottom z, top z, texture seed), stacked
FLOOR_HALF_SIZE = 8.0
TILE = 1.0  # floor tile side, metres
TILE_SEED = 42
WALL_HEIGHT, WALL_SEEDS = 3.0, (43, 44, 45, 46)  # at the floor's edge, each wall its own pattern
TARGET = np.array([0.0, 0.0, 0.7])  # where the cameras look: the middle of the stack
ORBIT_RADIUS, ORBIT_HEIGHT = 3.0, 1.6


# ----------------------------------------------------------------------------- scene
def four_fold(quadrant: np.ndarray) -> np.ndarray:
    """A texture unchanged by quarter turns: the square ``quadrant`` top-left and its three rotations. On
    a floor or a box top centred on the z axis this makes the surface itself four-fold symmetric."""
    n = quadrant.shape[0]
    canvas = np.zeros((2 * n, 2 * n, 3), np.uint8)
    canvas[:n, :n] = quadrant
    return sum(np.rot90(canvas, k) for k in range(4))  # the four copies fill disjoint quadrants


def texture(size_m: float, seed: int) -> np.ndarray:
    return synth.make_texture(size_m, size_m, seed, PIXELS_PER_METRE)


def tiled_floor() -> synth.Quad:
    """Floor tiles: one tile texture repeated, each quadrant the previous one turned by 90 degrees."""
    tiles = round(FLOOR_HALF_SIZE / TILE)
    quadrant = np.tile(texture(TILE, TILE_SEED), (tiles, tiles, 1))
    h = FLOOR_HALF_SIZE
    return synth.oriented_quad(2, 0.0, ((-h, h), (-h, h)), +1, four_fold(quadrant), 0.8)


def symmetric_box(half_width: float, z0: float, z1: float, seed: int) -> list[synth.Quad]:
    """A square box centred on the z axis: the same side texture on all four faces (each upright, read
    left to right from outside), a four-fold symmetric top."""
    side = synth.make_texture(2 * half_width, z1 - z0, seed, PIXELS_PER_METRE)
    span, height = (-half_width, half_width), (z0, z1)
    faces = [synth.oriented_quad(axis, sign * half_width, (span, height), sign, side, 0.9)
             for axis in (0, 1) for sign in (-1, +1)]
    top = four_fold(texture(half_width, seed + 100))
    return faces + [synth.oriented_quad(2, z1, (span, span), +1, top, 1.0)]


def far_walls() -> list[synth.Quad]:
    """The one cue that tells the quarter turns apart: a different pattern on each far wall, a band above
    the horizon behind the object, dimmed by the fog."""
    h, span, up = FLOOR_HALF_SIZE, (-FLOOR_HALF_SIZE, FLOOR_HALF_SIZE), (0.0, WALL_HEIGHT)
    sides = ((0, -1), (0, +1), (1, -1), (1, +1))  # (axis, side of the origin)
    return [synth.oriented_quad(axis, side * h, (span, up), -side,
                                synth.make_texture(2 * h, WALL_HEIGHT, seed, PIXELS_PER_METRE), 0.9)
            for (axis, side), seed in zip(sides, WALL_SEEDS, strict=True)]


def symmetric_part() -> list[synth.Quad]:
    """The floor and the stacked boxes: unchanged by a quarter turn about the z axis."""
    quads = [tiled_floor()]
    for half_width, z0, z1, seed in BOXES:
        quads += symmetric_box(half_width, z0, z1, seed)
    return quads


def build_orbit_scene() -> list[synth.Quad]:
    return symmetric_part() + far_walls()


# ----------------------------------------------------------------------------- trajectories
def look_at(position: np.ndarray, target: np.ndarray) -> Pose:
    d = target - position
    return synth.look_pose(position, np.arctan2(d[1], d[0]), np.arctan2(d[2], np.hypot(d[0], d[1])))


def smooth_wobble(n: int, amplitude: float, rng: np.random.Generator, cycles: float) -> np.ndarray:
    """(n,) smooth deterministic jitter: three sinusoids of random phase, up to ``cycles`` periods over
    the sequence (a hand sways slowly; it does not shake every frame)."""
    t = np.arange(n) / n
    freqs, phases = rng.uniform(1.0, cycles, 3), rng.uniform(0, 2 * np.pi, 3)
    return amplitude / 3 * np.sin(2 * np.pi * freqs * t[:, None] + phases).sum(1)


def orbit_poses(n: int, radius: float = ORBIT_RADIUS, height: float = ORBIT_HEIGHT, turns: float = 1.0,
                wobble: float = 1.0, seed: int = 0) -> list[Pose]:
    """``n`` cameras walking ``turns`` times around the object (counter-clockwise seen from above),
    each looking at it. ``wobble`` scales the hand-held sway (0: an exact circle, exact look-at):
    ~5 cm in radius and height, ~10 cm of aim at the object."""
    rng = np.random.default_rng(seed)
    cycles = 8 * turns
    angles = 2 * np.pi * turns * np.arange(n) / n
    r = radius + smooth_wobble(n, 0.05 * wobble, rng, cycles)
    z = height + smooth_wobble(n, 0.05 * wobble, rng, cycles)
    aim = np.stack([smooth_wobble(n, 0.1 * wobble, rng, cycles) for _ in range(3)], 1)
    return [look_at(np.array([r[i] * np.cos(a), r[i] * np.sin(a), z[i]]), TARGET + aim[i])
            for i, a in enumerate(angles)]


def ring_poses(n: int, seed: int = 0) -> list[Pose]:
    """One walk around the object stopping for ``n`` photos, in ring order: angular gaps from 0.4 to 1.6
    times the mean (a person, not a turntable), radius and height varying by up to 0.25 m and 0.15 m,
    the aim off the object's centre by up to 0.2 m."""
    rng = np.random.default_rng(seed)
    gaps = rng.uniform(0.4, 1.6, n)
    angles = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.cumsum(gaps) / gaps.sum()
    r = ORBIT_RADIUS + rng.uniform(-0.25, 0.25, n)
    z = ORBIT_HEIGHT + rng.uniform(-0.15, 0.15, n)
    aim = rng.uniform(-0.2, 0.2, (n, 3))
    return [look_at(np.array([r[i] * np.cos(a), r[i] * np.sin(a), z[i]]), TARGET + aim[i])
            for i, a in enumerate(angles)]


# ----------------------------------------------------------------------------- files
def write_orbit_video(path: str | Path, n_frames: int, size: tuple[int, int] = (640, 480),
                      fps: float = synth.FPS) -> list[Pose]:
    """One turn around the object in ``n_frames`` frames, H.264 at ``fps``; returns the truth pose of
    every video frame (frame i is shown at i / fps)."""
    quads, k = build_orbit_scene(), synth.intrinsics(*size)
    poses = orbit_poses(n_frames)
    synth.write_video(Path(path), [synth.render(quads, p, k) for p in poses], fps)
    return poses


def write_ring_of_stills(folder: str | Path, n: int = 47, size: tuple[int, int] = (640, 480),
                         seed: int = 0) -> dict[str, Pose]:
    """``n`` JPEG photos on one ring around the object, named photo_000.jpg ... in ring order; returns
    the truth pose by file name."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    quads, k = build_orbit_scene(), synth.intrinsics(*size)
    truth = {}
    for i, pose in enumerate(ring_poses(n, seed)):
        name = f"photo_{i:03d}.jpg"
        bgr = cv2.cvtColor(synth.render(quads, pose, k), cv2.COLOR_RGB2BGR)
        cv2.imwrite(str(folder / name), bgr, [cv2.IMWRITE_JPEG_QUALITY, 92])
        truth[name] = pose
    return truth
