"""Generators of bad input for tests/test_bad_input.py: each writes one tiny hostile file or folder under a
temporary folder and returns its path. Nothing here is slow: images are 32x24, datasets have 3 frames."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import torch

from reloc.geometry import Pose, pose_to_cambridge, pose_to_nerfstudio, rotvec_to_quat
from tests.inputs import grey_frames, write_colmap_model, write_image, write_video

W, H = 32, 24
SIZE = (W, H)
NAMES = [f"images/frame_{i:03d}.png" for i in range(3)]


# ----------------------------------------------------------------------------- images and videos
def unusual_image(path: Path, kind: str) -> Path:
    """Images a camera or a tool may well write: grey, 16-bit, with alpha, a 40:1 strip."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    pixels = {
        "grey": lambda: rng.integers(0, 255, (H, W), dtype=np.uint8),
        "16-bit": lambda: rng.integers(0, 65535, (H, W, 3), dtype=np.uint16),
        "rgba": lambda: rng.integers(0, 255, (H, W, 4), dtype=np.uint8),
        "extreme aspect ratio": lambda: rng.integers(0, 255, (4, 160, 3), dtype=np.uint8),
    }[kind]()
    cv2.imwrite(str(path), pixels)
    return path


def folder_with_a_corrupt_image(root: Path) -> Path:
    for i in range(4):
        write_image(root / f"frame_{i:03d}.png", i, SIZE)
    (root / "frame_002.png").write_bytes(b"\x89PNG\r\n\x1a\n" + os.urandom(200))  # a PNG header, then noise
    return root


def bad_video(path: Path, kind: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "truncated":
        data = write_video(path.with_name("whole.mp4"), grey_frames(12, SIZE), codec="mpeg4").read_bytes()
        path.write_bytes(data[: len(data) // 3])
    elif kind == "corrupted":  # not a container at all: random bytes named .mp4
        path.write_bytes(os.urandom(4096))
    return path


# ----------------------------------------------------------------------------- checkpoints
class _Payload:
    """Unpickling this creates ``marker``: proof that a checkpoint loader ran foreign code."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def bad_checkpoint(path: Path, kind: str, good: Path | None = None, marker: Path | None = None) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if kind == "corrupt":  # a real checkpoint cut in the middle
        data = good.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif kind == "foreign":  # a valid torch file that reloc did not write
        torch.save({"state_dict": {"w": torch.zeros(3)}, "epoch": 4}, path)
    elif kind == "malicious":
        torch.save({"backbone": _Payload(marker)}, path)
    return path


# ----------------------------------------------------------------------------- datasets
def _poses() -> list[Pose]:
    return [Pose([0.3 * i, 0.0, -0.2 * i], rotvec_to_quat([0.0, 0.2 * i, 0.05])) for i in range(3)]


def nerfstudio(root: Path, break_it=None) -> Path:
    """A 3-frame nerfstudio dataset (2 train, 1 test); ``break_it(meta)`` damages transforms.json."""
    for i, name in enumerate(NAMES):
        write_image(root / name, i, SIZE)
    frames = [{"file_path": name, "transform_matrix": pose_to_nerfstudio(pose).tolist()}
              for name, pose in zip(NAMES, _poses())]
    meta = {"fl_x": 30.0, "fl_y": 30.0, "cx": 16.0, "cy": 12.0, "w": W, "h": H, "frames": frames,
            "train_filenames": NAMES[:2], "test_filenames": NAMES[2:]}
    if break_it is not None:
        break_it(meta)
    (root / "transforms.json").write_text(json.dumps(meta))
    return root


def _set_matrix(value):
    def damage(meta):
        for frame in meta["frames"]:  # every frame, so that any split meets it
            frame["transform_matrix"] = value
    return damage


def _nan_matrix():
    T = np.eye(4)
    T[1, 2] = np.nan
    return T.tolist()


NERFSTUDIO_DAMAGE = {
    "missing keys": lambda meta: meta["frames"][2].pop("transform_matrix"),
    "NaN in a pose": _set_matrix(_nan_matrix()),
    "all-zero pose": _set_matrix(np.zeros((4, 4)).tolist()),
    "not a rotation": _set_matrix((np.diag([2.0, 1.0, 1.0, 1.0])).tolist()),
    "a reflection": _set_matrix(np.diag([1.0, 1.0, -1.0, 1.0]).tolist()),
    "wrong token count": _set_matrix([[1, 0, 0], [0, 1, 0]]),
    "unknown split name": lambda meta: meta["test_filenames"].append("images/no_such_frame.png"),
    "principal point outside": lambda meta: meta.update(cx=500.0),
    "negative focal length": lambda meta: meta.update(fl_x=-30.0),
}


def nerfstudio_invalid_json(root: Path) -> Path:
    nerfstudio(root)
    (root / "transforms.json").write_text('{"frames": [{"file_path": "images/frame_000.png",')
    return root


def sevenscenes(root: Path, pose_text: str | None = None) -> Path:
    """seq-01 (two frames, train), seq-02 (one, test); ``pose_text`` replaces the test frame's pose file."""
    for (seq, frame), pose in zip((("seq-01", 0), ("seq-01", 1), ("seq-02", 0)), _poses()):
        write_image(root / seq / f"frame-{frame:06d}.color.png", 0, SIZE)
        (root / seq / f"frame-{frame:06d}.pose.txt").write_text(
            "\n".join(" ".join(f"{v:.9f}" for v in row) for row in pose.camera_to_world()) + "\n")
    (root / "TrainSplit.txt").write_text("sequence1\n")
    (root / "TestSplit.txt").write_text("sequence2\n")
    if pose_text is not None:
        (root / "seq-02" / "frame-000000.pose.txt").write_text(pose_text)
    return root


SEVENSCENES_DAMAGE = {
    "wrong token count": "1 0 0 0\n0 1 0 0\n0 0 1 0\n",
    "NaN in a pose": "1 0 0 0\n0 nan 0 0\n0 0 1 0\n0 0 0 1\n",
    "all-zero pose": "0 0 0 0\n0 0 0 0\n0 0 0 0\n0 0 0 0\n",
    "not a number": "1 0 0 0\n0 one 0 0\n0 0 1 0\n0 0 0 1\n",
}


def cambridge(root: Path, test_line: str | None = None) -> Path:
    """Two train images and one test image; ``test_line`` replaces the test listing's data line."""
    lines = []
    for i, pose in enumerate(_poses()):
        name = f"seq1/frame{i:05d}.png"
        write_image(root / name, i, SIZE)
        c, q = pose_to_cambridge(pose)
        lines.append(f"{name} " + " ".join(f"{v:.9f}" for v in (*c, *q)))
    listings = {"train": lines[:2], "test": [test_line or lines[2]]}
    for split, data in listings.items():
        header = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
        (root / f"dataset_{split}.txt").write_text(header + "\n".join(data) + "\n")
    return root


CAMBRIDGE_DAMAGE = {
    "wrong token count": "seq1/frame00002.png 1 2 3 1 0 0",
    "NaN in a pose": "seq1/frame00002.png 1 2 nan 1 0 0 0",
    "all-zero quaternion": "seq1/frame00002.png 1 2 3 0 0 0 0",
}


def colmap(root: Path, principal_point_x: float = 16.0, test_names: str = "images/frame_002.png") -> Path:
    """A 3-image COLMAP text model; a principal point or a split name can be made wrong."""
    names = [Path(n).name for n in NAMES]
    return write_colmap_model(root, _poses(), names, params=[30.0, 30.0, principal_point_x, 12.0], size=SIZE,
                              train=names[:2], test=[Path(test_names).name], first_seed=1)


# ----------------------------------------------------------------------------- outputs
def unwritable_folder(tmp_path: Path) -> Path:
    """A folder nothing can be created in, even by root: a path below a regular file."""
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    return blocker / "out"
