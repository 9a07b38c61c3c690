"""A small procedural scene for the no-argument demo: a textured room with a few boxes, rendered by ray
casting in numpy from known camera poses (exact ground truth, nothing downloaded, nothing read from disk).

``write_demo_dataset(root)`` writes
  root/transforms.json, root/images/train_*.png, root/images/test_*.png   a nerfstudio dataset (train/test)
  root/test.mp4                                                              the test trajectory as a video
  root/test_groundtruth.txt                                                  its poses, TUM format
Training views come from two loops around the room, the test video from a third loop between them, so the
model has to interpolate, as on real captures.
World: metres, z up; cameras in OpenCV axes (x right, y down, z forward), as everywhere in reloc.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np

from reloc.datasets import Intrinsics
from reloc.geometry import Pose, pose_to_nerfstudio, rotmat_to_quat

VERSION = 1  # bump when the scene or the trajectories change: the demo cache is keyed on it
WIDTH, HEIGHT = 256, 192
HFOV_DEG = 70.0
FPS = 30.0
ROOM = ((-4.0, 4.0), (-3.0, 3.0), (0.0, 3.0))  # x, y, z ranges of the room, metres
BOXES = (  # (centre x, centre y, size x, size y, height)
    (0.0, 0.0, 0.6, 0.6, 1.0),
    (3.3, 2.3, 0.8, 0.8, 1.8),
    (-3.2, -2.2, 1.0, 0.8, 1.3),
    (3.2, -2.3, 0.7, 0.9, 2.2),
    (-3.3, 2.2, 0.9, 0.9, 0.9),
)
PIXELS_PER_METRE = 48


@dataclass(frozen=True)
class Quad:
    """An axis-aligned rectangle: ``axis`` is its normal, at ``offset``; ``ranges`` on the two other axes;
    ``facing`` (+1/-1) the side of the axis it is seen from (room walls face in, boxes out)."""

    axis: int
    offset: float
    ranges: tuple[tuple[float, float], tuple[float, float]]
    facing: int
    texture: np.ndarray  # RGB uint8 covering the whole rectangle
    brightness: float

    @property
    def other_axes(self) -> tuple[int, int]:
        return tuple(a for a in range(3) if a != self.axis)

    def seen_from(self, point: np.ndarray) -> bool:
        return (point[self.axis] - self.offset) * self.facing > 0


def intrinsics(width: int = WIDTH, height: int = HEIGHT) -> Intrinsics:
    f = 0.5 * width / np.tan(np.radians(HFOV_DEG) / 2)
    return Intrinsics(f, f, width / 2, height / 2, width, height)


# ----------------------------------------------------------------------------- scene
def make_texture(width_m: float, height_m: float, seed: int,
                 pixels_per_metre: float = PIXELS_PER_METRE) -> np.ndarray:
    """A unique pattern per surface: a coloured gradient, random shapes and a large label."""
    rng = np.random.default_rng(seed)
    w, h = max(16, int(width_m * pixels_per_metre)), max(16, int(height_m * pixels_per_metre))
    base = rng.uniform(60, 200, 3)
    ramp = np.linspace(0.7, 1.3, w)[None, :, None] * np.linspace(1.2, 0.8, h)[:, None, None]
    tex = np.clip(base * ramp, 0, 255).astype(np.uint8)
    for _ in range(int(8 * width_m * height_m) + 6):
        color = tuple(int(c) for c in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        size = int(rng.integers(4, max(6, min(w, h) // 3)))
        kind = rng.integers(0, 3)
        if kind == 0:
            cv2.rectangle(tex, (x, y), (x + size, y + size // 2), color, -1)
        elif kind == 1:
            cv2.circle(tex, (x, y), size // 2, color, -1)
        else:
            cv2.line(tex, (x, y), (x + size, y + int(rng.integers(-size, size))), color, 3)
    scale = min(w, h) / 120
    cv2.putText(tex, f"{seed:02d}", (w // 2 - int(20 * scale), h // 2 + int(12 * scale)),
                cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), max(1, int(3 * scale)))
    return tex


def _quad(axis: int, offset: float, ranges, facing: int, seed: int, brightness: float) -> Quad:
    (a0, a1), (b0, b1) = ranges
    return oriented_quad(axis, offset, ranges, facing, make_texture(a1 - a0, b1 - b0, seed), brightness)


def oriented_quad(axis: int, offset: float, ranges, facing: int, tex: np.ndarray, brightness: float) -> Quad:
    """The texture is laid out so that it reads left-to-right, upright, when seen from the facing side."""
    if axis != 2:
        tex = tex[::-1]  # texture rows run down, z runs up
        normal = np.zeros(3)
        normal[axis] = facing
        right = np.cross(-normal, [0.0, 0.0, 1.0])  # a viewer's right when facing the surface
        first = next(a for a in range(3) if a != axis)
        if right[first] < 0:
            tex = tex[:, ::-1]
    return Quad(axis, offset, ranges, facing, np.ascontiguousarray(tex), brightness)


def build_scene() -> list[Quad]:
    (x0, x1), (y0, y1), (z0, z1) = ROOM
    quads = [
        _quad(2, z0, ((x0, x1), (y0, y1)), +1, 1, 0.75),  # floor
        _quad(2, z1, ((x0, x1), (y0, y1)), -1, 2, 0.95),  # ceiling
        _quad(0, x0, ((y0, y1), (z0, z1)), +1, 3, 0.85),
        _quad(0, x1, ((y0, y1), (z0, z1)), -1, 4, 0.9),
        _quad(1, y0, ((x0, x1), (z0, z1)), +1, 5, 1.0),
        _quad(1, y1, ((x0, x1), (z0, z1)), -1, 6, 0.8),
    ]
    for i, (cx, cy, sx, sy, h) in enumerate(BOXES):
        bx, by = (cx - sx / 2, cx + sx / 2), (cy - sy / 2, cy + sy / 2)
        seed = 10 + 5 * i
        quads += [
            _quad(2, h, (bx, by), +1, seed, 1.0),
            _quad(0, bx[0], (by, (0.0, h)), -1, seed + 1, 0.7),
            _quad(0, bx[1], (by, (0.0, h)), +1, seed + 2, 0.9),
            _quad(1, by[0], (bx, (0.0, h)), -1, seed + 3, 0.8),
            _quad(1, by[1], (bx, (0.0, h)), +1, seed + 4, 0.95),
        ]
    return quads


# ----------------------------------------------------------------------------- rendering
def render(quads: list[Quad], pose: Pose, k: Intrinsics) -> np.ndarray:
    """RGB uint8 image seen from ``pose``: nearest surface per pixel, bilinear texture lookup, mild fog."""
    u, v = np.meshgrid(np.arange(k.width) + 0.5, np.arange(k.height) + 0.5)
    rays = (np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], -1) @ pose.rotation.T).reshape(-1, 3)
    origin = pose.position
    depth = np.full(len(rays), np.inf)
    owner = np.full(len(rays), -1)
    hit_a, hit_b = np.zeros(len(rays)), np.zeros(len(rays))
    for i, q in enumerate(quads):
        if not q.seen_from(origin):  # back faces are hidden behind front faces anyway
            continue
        (a, b), ((a0, a1), (b0, b1)) = q.other_axes, q.ranges
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (q.offset - origin[q.axis]) / rays[:, q.axis]
            ha, hb = origin[a] + t * rays[:, a], origin[b] + t * rays[:, b]
            nearest = (t > 1e-6) & (t < depth) & (ha >= a0) & (ha <= a1) & (hb >= b0) & (hb <= b1)
        depth[nearest], owner[nearest] = t[nearest], i
        hit_a[nearest], hit_b[nearest] = ha[nearest], hb[nearest]
    image = np.zeros((len(rays), 3))
    for i in np.unique(owner[owner >= 0]):
        q, m = quads[i], owner == i
        (a0, a1), (b0, b1) = q.ranges
        th, tw = q.texture.shape[:2]
        x = (hit_a[m] - a0) / (a1 - a0) * (tw - 1)
        y = (hit_b[m] - b0) / (b1 - b0) * (th - 1)
        image[m] = bilinear(q.texture, x, y) * q.brightness
    fog = 1.0 / (1.0 + 0.01 * np.where(np.isfinite(depth), depth, 0.0) ** 2)
    return np.clip(image * fog[:, None], 0, 255).astype(np.uint8).reshape(k.height, k.width, 3)


def bilinear(texture: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    h, w = texture.shape[:2]
    x0 = np.clip(np.floor(x).astype(int), 0, w - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, h - 2)
    fx, fy = np.clip(x - x0, 0, 1)[:, None], np.clip(y - y0, 0, 1)[:, None]
    t = texture.astype(np.float32)
    top = t[y0, x0] * (1 - fx) + t[y0, x0 + 1] * fx
    bottom = t[y0 + 1, x0] * (1 - fx) + t[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


# ----------------------------------------------------------------------------- trajectories
def look_pose(position: np.ndarray, yaw: float, pitch: float) -> Pose:
    """Camera at ``position`` looking along (yaw, pitch) in a z-up world, no roll; OpenCV camera axes."""
    forward = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return Pose(position, rotmat_to_quat(np.stack([right, down, forward], axis=1)))


def loop(n: int, radii: tuple[float, float], height: float, phase: float, look_around: float) -> list[Pose]:
    """``n`` poses along an ellipse, looking ahead and swinging left/right by up to ``look_around`` rad."""
    poses = []
    for s in np.linspace(0, 2 * np.pi, n, endpoint=False):
        pos = np.array([radii[0] * np.cos(s), radii[1] * np.sin(s), height + 0.1 * np.sin(2 * s)])
        tangent = np.arctan2(radii[1] * np.cos(s), -radii[0] * np.sin(s))
        yaw = tangent + look_around * np.sin(3 * s + phase)
        pitch = np.radians(-5.0) + np.radians(6.0) * np.sin(2 * s + phase)
        poses.append(look_pose(pos, yaw, pitch))
    return poses


def train_poses() -> list[Pose]:
    return (loop(160, (2.5, 1.7), 1.4, 0.0, np.radians(60)) +
            loop(160, (1.5, 1.05), 1.7, 1.0, np.radians(60)))


def test_poses() -> list[Pose]:
    return loop(240, (2.0, 1.35), 1.55, 0.5, np.radians(50))


# ----------------------------------------------------------------------------- files
def write_video(path: Path, frames: list[np.ndarray], fps: float = FPS,
                pts: np.ndarray | None = None) -> Path:
    """H.264 mp4; frame i is shown at pts[i] / fps seconds (default i / fps: the ground truth's timestamps).
    yuv420p needs even sizes: an odd last row or column is dropped."""
    import av

    h, w = (frames[0].shape[0] // 2) * 2, (frames[0].shape[1] // 2) * 2
    with av.open(str(path), "w") as out:
        rate = Fraction(fps).limit_denominator(1000)
        stream = out.add_stream("libx264", rate=rate, options={"crf": "18", "preset": "fast"})
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        stream.time_base = 1 / rate
        for i, rgb in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb[:h, :w]), format="rgb24")
            frame.pts = i if pts is None else int(pts[i])
            out.mux(stream.encode(frame))
        out.mux(stream.encode())
    return path


def write_demo_dataset(root: str | Path, step: int = 1, size: tuple[int, int] = (WIDTH, HEIGHT)) -> Path:
    """Render the scene and write the dataset, the test video and its ground truth under ``root``.
    ``step`` keeps every step-th pose and ``size`` shrinks the images (tiny datasets for tests)."""
    from reloc.stream.tum import write_tum

    root = Path(root)
    (root / "images").mkdir(parents=True, exist_ok=True)
    quads, k = build_scene(), intrinsics(*size)
    splits = {"train": train_poses()[::step], "test": test_poses()[::step]}
    frames, names, test_images = [], {"train": [], "test": []}, []
    for split, poses in splits.items():
        for i, pose in enumerate(poses):
            rgb = render(quads, pose, k)
            name = f"images/{split}_{i:04d}.png"
            cv2.imwrite(str(root / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            frames.append({"file_path": name, "transform_matrix": pose_to_nerfstudio(pose).tolist()})
            names[split].append(name)
            if split == "test":
                test_images.append(rgb)
    meta = {"camera_model": "PINHOLE", "fl_x": k.fx, "fl_y": k.fy, "cx": k.cx, "cy": k.cy, "w": k.width,
            "h": k.height, "train_filenames": names["train"], "test_filenames": names["test"], "frames": frames}
    (root / "transforms.json").write_text(json.dumps(meta, indent=1))
    fps = FPS / step
    write_video(root / "test.mp4", test_images, fps)
    write_tum(root / "test_groundtruth.txt", [i / fps for i in range(len(test_images))], splits["test"])
    return root
