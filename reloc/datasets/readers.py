"""One small reader per dataset layout, each reading the listed train and test splits (and all);
open_dataset picks one, checks the split and carves val / train / trainval from the listed train."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np

from reloc.datasets.base import (
    Dataset,
    DatasetError,
    Frame,
    Intrinsics,
    MissingSplitError,
    check_images_exist,
    parse_floats,
    require_file,
)
from reloc.datasets.validate import (
    check_camera_to_world,
    check_finite,
    check_frame,
    check_intrinsics,
    check_quaternion,
    check_split_names,
)
from reloc.geometry import (
    pose_from_cambridge,
    pose_from_nerfstudio,
    pose_from_sevenscenes,
    pose_from_world_to_camera,
)


def checked(frame: Frame, where: str) -> Frame:
    check_frame(frame, where)
    return frame


# ----------------------------------------------------------------------------- Cambridge Landmarks
def read_cambridge(root: Path, split: str) -> Dataset:
    """``dataset_train.txt`` / ``dataset_test.txt``: 3 header lines, then ``image X Y Z W P Q R``."""
    frames: list[Frame] = []
    for s in ("train", "test") if split == "all" else (split,):
        listing = require_file(root / f"dataset_{s}.txt", "Cambridge Landmarks split file", MissingSplitError)
        lines = listing.read_text().splitlines()
        for lineno, line in enumerate(lines[3:], start=4):
            if not line.strip():
                continue
            name, _, rest = line.strip().partition(" ")
            where = f"{listing}:{lineno} ({name})"
            v = parse_floats(rest, 7, where)
            check_finite(v[:3], "camera centre", where)
            check_quaternion(v[3:], where)
            frames.append(checked(Frame(root / name, pose_from_cambridge(v[:3], v[3:]), name), where))
        check_images_exist(frames, listing)
    return Dataset(root, "cambridge", split, frames, units="m")


# ----------------------------------------------------------------------------- 7-Scenes
# Colour camera of the Kinect used for 7-Scenes: 640x480; focal 525 px as used by DSAC*/ACE for RGB.
SEVENSCENES_INTRINSICS = Intrinsics(525.0, 525.0, 320.0, 240.0, 640, 480)


def _sevenscenes_sequences(listing: Path) -> list[str]:
    seqs = []
    for lineno, line in enumerate(listing.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        m = re.fullmatch(r"\s*sequence(\d+)\s*", line)
        if not m:
            raise DatasetError(f"{listing}:{lineno}: expected a line such as 'sequence2', got {line!r}")
        seqs.append(f"seq-{int(m.group(1)):02d}")
    return seqs


def read_sevenscenes(root: Path, split: str) -> Dataset:
    frames: list[Frame] = []
    for s in ("Train", "Test") if split == "all" else (split.capitalize(),):
        listing = require_file(root / f"{s}Split.txt", "7-Scenes split file", MissingSplitError)
        for seq in _sevenscenes_sequences(listing):
            seq_dir = root / seq
            if not seq_dir.is_dir():
                raise DatasetError(f"{listing}: sequence folder not found: {seq_dir}")
            pose_files = sorted(seq_dir.glob("frame-*.pose.txt"))
            if not pose_files:
                raise DatasetError(f"{seq_dir}: no frame-XXXXXX.pose.txt files")
            for pose_file in pose_files:
                stem = pose_file.name[: -len(".pose.txt")]
                image = next((p for p in (seq_dir / f"{stem}.color.png", seq_dir / f"{stem}.color.jpg")
                              if p.is_file()), None)
                if image is None:
                    raise DatasetError(f"{pose_file}: no matching {stem}.color.png or .color.jpg")
                T = parse_floats(pose_file.read_text(), 16, str(pose_file)).reshape(4, 4)
                check_camera_to_world(T, str(pose_file))
                frame = Frame(image, pose_from_sevenscenes(T), f"{seq}/{stem}", SEVENSCENES_INTRINSICS)
                frames.append(checked(frame, str(pose_file)))
    return Dataset(root, "7scenes", split, frames, units="m")


# ----------------------------------------------------------------------------- nerfstudio
def _split_names(root: Path, meta: dict, split: str, source: Path) -> tuple[set[str] | None, str]:
    """Image names of a split from ``train_filenames``/``test_filenames`` or ``train.txt``/``test.txt``,
    and where they were listed (for errors)."""
    if split == "all":
        return None, ""
    key = f"{split}_filenames"
    if key in meta:
        return {str(Path(str(n))) for n in meta[key]}, f"{source}: '{key}'"
    listing = root / f"{split}.txt"
    if listing.is_file():
        names = {str(Path(line.strip())) for line in listing.read_text().splitlines() if line.strip()}
        return names, str(listing)
    raise MissingSplitError(f"{source}: no '{key}' key and no {listing.name} beside it; "
                       f"cannot make the {split!r} split (use split 'all')")


def _nerfstudio_intrinsics(meta: dict, source: Path) -> Intrinsics | None:
    """The full-size intrinsics of transforms.json, if it gives them all."""
    keys = ("fl_x", "fl_y", "cx", "cy", "w", "h")
    if not all(k in meta for k in keys):
        return None
    try:
        fx, fy, cx, cy, w, h = (float(meta[k]) for k in keys)
        intr = Intrinsics(fx, fy, cx, cy, int(w), int(h))
    except (TypeError, ValueError, OverflowError):
        raise DatasetError(f"{source}: intrinsics {', '.join(keys)} must be numbers") from None
    check_intrinsics(intr, str(source))
    return intr


def _matrix(entry: dict, where: str) -> np.ndarray:
    try:
        T = np.asarray(entry["transform_matrix"], dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: 'transform_matrix' must be a 4x4 list of numbers") from None
    if T.size != 16:
        raise DatasetError(f"{where}: 'transform_matrix' must be 4x4 (16 numbers), got {T.size}")
    return T.reshape(4, 4)


def _image_size(path: Path) -> tuple[int, int]:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"cannot read image {path}")
    return img.shape[1], img.shape[0]


def read_nerfstudio(root: Path, split: str) -> Dataset:
    source = require_file(root / "transforms.json", "nerfstudio transforms.json")
    try:
        meta = json.loads(source.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{source}:{e.lineno}: invalid JSON ({e.msg})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise DatasetError(f"{source}: no 'frames' list")
    wanted, listing = _split_names(root, meta, split, source)
    full = _nerfstudio_intrinsics(meta, source)
    frames: list[Frame] = []
    names: list[str] = []
    intr = None
    for i, entry in enumerate(meta["frames"]):
        where = f"{source}: frames[{i}]"
        if not isinstance(entry, dict) or "file_path" not in entry or "transform_matrix" not in entry:
            raise DatasetError(f"{where}: needs 'file_path' and 'transform_matrix'")
        name = str(Path(str(entry["file_path"])))
        names.append(name)
        if wanted is not None and name not in wanted:
            continue
        where = f"{where} ({name})"
        T = _matrix(entry, where)
        check_camera_to_world(T, where)
        image = root / name
        if not image.is_file():
            raise DatasetError(f"{where}: image not found: {image}")
        if full is not None and intr is None:
            # Intrinsics are given for (w, h); images on disk may be downscaled: rescale to the first one.
            intr = full.scaled_to(*_image_size(image))
        frames.append(checked(Frame(image, pose_from_nerfstudio(T), name, intr), where))
    check_split_names(wanted, names, listing)
    if wanted is not None and not frames:
        raise DatasetError(f"{source}: the {split!r} split names no frame of transforms.json")
    frames.sort(key=lambda f: f.name)  # transforms.json order is arbitrary; video order is by name
    return Dataset(root, "nerfstudio", split, frames, distortion=_nerfstudio_distortion(meta, source),
                   lens=str(meta.get("camera_model", "OPENCV")))


def _nerfstudio_distortion(meta: dict, source: Path) -> np.ndarray:
    try:
        return np.array([float(meta.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2")])
    except (TypeError, ValueError):
        raise DatasetError(f"{source}: distortion k1, k2, p1, p2 must be numbers") from None


# ----------------------------------------------------------------------------- COLMAP sparse model
def find_colmap_model(root: Path) -> Path | None:
    for cand in (root, root / "sparse", root / "sparse" / "0"):
        if any((cand / f"images{ext}").is_file() and (cand / f"cameras{ext}").is_file() for ext in (".bin", ".txt")):
            return cand
    return None


def read_colmap(root: Path, split: str) -> Dataset:
    """A COLMAP model (``cameras/images/points3D`` as .bin or .txt) read with pycolmap; images under
    ``root/images``; split from ``train.txt`` / ``test.txt`` (image names) at ``root``."""
    from reloc.colmap import load_pycolmap

    pycolmap = load_pycolmap()
    model_dir = find_colmap_model(root)  # open_dataset found it there
    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # pycolmap raises plain RuntimeError/ValueError on malformed files
        raise DatasetError(f"{model_dir}: cannot read COLMAP model: {e}") from None
    image_dir = root / "images" if (root / "images").is_dir() else root
    wanted, listing = _split_names(root, {}, split, model_dir)
    check_split_names(wanted, (image.name for image in rec.images.values()), listing)
    frames: list[Frame] = []
    for image in sorted(rec.images.values(), key=lambda im: im.name):
        if not image.has_pose or (wanted is not None and image.name not in wanted):
            continue
        where = f"{model_dir}: image {image.name}"
        cam = image.camera
        fx, fy = cam.focal_length_x, cam.focal_length_y
        intr = Intrinsics(fx, fy, cam.principal_point_x, cam.principal_point_y, cam.width, cam.height)
        m = image.cam_from_world().matrix()
        check_camera_to_world(m, where)
        pose = pose_from_world_to_camera(m[:, :3], m[:, 3])
        frame = Frame(image_dir / image.name, pose, image.name, intr, opencv_distortion(cam))
        frames.append(checked(frame, where))
    check_images_exist(frames, model_dir)
    if not frames:
        raise DatasetError(f"{model_dir}: no registered image in the {split!r} split")
    camera = rec.cameras[min(rec.cameras)]  # reloc.label writes one camera per video
    return Dataset(root, "colmap", split, frames, distortion=opencv_distortion(camera), lens=camera.model.name)


def opencv_distortion(camera) -> np.ndarray | None:
    """A COLMAP camera's distortion as OpenCV's (k1, k2, p1, p2); None for a lens outside the pinhole family."""
    from reloc.colmap import TO_OPENCV

    to_opencv = TO_OPENCV.get(camera.model.name)
    return None if to_opencv is None else np.array(to_opencv(*camera.params)[4:8], dtype=float)
