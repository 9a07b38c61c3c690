"""One writer per kind of test input: images, videos, COLMAP models, and the tiny training config.

Tests reach these through the factory fixtures of tests/conftest.py (``make_image``, ``make_video``,
``make_colmap_model``); code that cannot take a fixture (the generators of tests/bad_inputs.py) imports them
from here. Nothing here imports pycolmap at import time: tests/conftest.py loads it first, as reloc does.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from itertools import chain
from pathlib import Path

import av
import cv2
import numpy as np

from reloc.geometry import Pose, pose_to_colmap, quat_to_rotmat
from reloc.posenet.trainer import TrainConfig

# The smallest model that trains in seconds: one epoch of two steps on 64/56 images, most of the backbone
# frozen. With its map (the default), as reloc.train writes one; tests that need no map say map=False.
TINY_TRAIN = TrainConfig(epochs=1, max_steps=2, batch_size=4, short_side=64, crop_size=56, freeze=12)


# ----------------------------------------------------------------------------- images
def write_image(path: Path, seed: int = 0, size: tuple[int, int] = (64, 48)) -> Path:
    """A ``size`` (w, h) PNG of uniform noise drawn from ``seed``, written with its folders."""
    path.parent.mkdir(parents=True, exist_ok=True)
    w, h = size
    cv2.imwrite(str(path), np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8))
    return path


def frame_image(i: int, w: int = 64, h: int = 48) -> np.ndarray:
    """Synthetic frame ``i``: flat grey 20 * i with a white 5-pixel column at x = 5 * i, so that a decoded
    frame can be told from its neighbours."""
    img = np.full((h, w, 3), 20 * i % 256, np.uint8)
    img[:, (5 * i) % w:(5 * i) % w + 5] = 255
    return img


def grey_frames(n: int, size: tuple[int, int] = (64, 48), step: int = 20) -> list[np.ndarray]:
    """``n`` flat frames of ``size`` (w, h), frame i of grey level step * i (mod 256)."""
    w, h = size
    return [np.full((h, w, 3), step * i % 256, np.uint8) for i in range(n)]


# ----------------------------------------------------------------------------- videos
def write_video(path: Path, frames: int | Iterable[np.ndarray], fps: int = 10, codec: str = "libx264",
                size: tuple[int, int] = (64, 48)) -> Path:
    """Encode ``frames`` (RGB uint8 arrays of one size, any iterable) into ``path`` at ``fps``; a count n
    instead encodes ``frame_image(0..n-1)`` of ``size`` (w, h). Frame i has pts i (time i / fps); mjpeg
    is written full-range (yuvj420p), other codecs yuv420p."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(frames, int):
        frames = (frame_image(i, *size) for i in range(frames))
    frames = iter(frames)
    first = next(frames)
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=fps)
        stream.height, stream.width = first.shape[:2]
        stream.pix_fmt = "yuvj420p" if codec == "mjpeg" else "yuv420p"
        for i, rgb in enumerate(chain([first], frames)):
            frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
            frame.pts = i
            container.mux(stream.encode(frame))
        container.mux(stream.encode())
    return path


# ----------------------------------------------------------------------------- COLMAP models
def write_colmap_model(root: Path, poses: Sequence[Pose], names: Sequence[str] | None = None,
                       camera_model: str = "PINHOLE", params: Sequence[float] = (50.0, 51.0, 32.0, 24.0),
                       size: tuple[int, int] = (64, 48), train: Sequence[str] | None = None,
                       test: Sequence[str] | None = None, first_seed: int = 0) -> Path:
    """A COLMAP dataset folder: one noise image per pose at ``root/images/NAME`` (``names``, by default
    im0.png, im1.png, ...; image k drawn from seed first_seed + k), a text model in ``root/sparse`` with one
    ``camera_model`` camera of ``size`` (w, h) and ``params``, and, where given, the ``train`` and ``test``
    image names in train.txt and test.txt (names need not exist: a split can be made wrong)."""
    import pycolmap

    names = list(names) if names is not None else [f"im{i}.png" for i in range(len(poses))]
    w, h = size
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model=camera_model, width=w, height=h, params=list(params),
                                                    camera_id=1))
    for i, (name, pose) in enumerate(zip(names, poses, strict=True), start=1):
        write_image(root / "images" / name, first_seed + i - 1, size)
        q, t = pose_to_colmap(pose)
        image = pycolmap.Image(name=name, camera_id=1, image_id=i)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(quat_to_rotmat(q)), t))
    (root / "sparse").mkdir(parents=True)
    rec.write_text(str(root / "sparse"))
    for split, listed in (("train", train), ("test", test)):
        if listed is not None:
            (root / f"{split}.txt").write_text("".join(f"{n}\n" for n in listed))
    return root
