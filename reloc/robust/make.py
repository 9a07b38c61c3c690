"""Corrupted clips of a dataset split, for robustness runs.

For every corruption and level, ``OUT/<corruption>_<level>.mp4`` (H.264 via PyAV; the presentation
time of each frame is its original frame number / fps, so gaps between test stretches stay gaps in
the video's own time) and ``OUT/<corruption>_<level>/`` (PNG frames + a nerfstudio ``transforms.json``
with the same poses, the intrinsics of the corrupted images and ``test_filenames``, so
``reloc.datasets`` opens it as ``OUT/night_3:test``). Also ``OUT/grid.png`` and ``OUT/clips.json``.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np

from reloc.datasets import Dataset, Intrinsics
from reloc.datasets.lens import dataset_camera
from reloc.errors import output_error
from reloc.geometry import pose_to_nerfstudio
from reloc.log import progress
from reloc.outputs import write_text_atomic
from reloc.posenet.preprocess import load_rgb
from reloc.robust.corruptions import corrupt, frame_rng
from reloc.robust.grid import save_grid
from reloc.robust.sequences import frame_numbers
from reloc.synthetic.scene import write_video

CLEAN = "clean"


def corrupt_clip(
    images: list[np.ndarray], corruption: str, level: int, seed: int, intrinsics: Intrinsics | None
) -> tuple[list[np.ndarray], Intrinsics | None]:
    """Corrupt every frame of a clip. The lens change (zoom) draws one lens per clip: a camera does not
    change its focal length between frames, and the clip's intrinsics stay one set."""
    if corruption == CLEAN:
        return list(images), intrinsics
    out, new_intr = [], intrinsics
    for i, image in enumerate(images):
        rng = frame_rng(seed, corruption, level, 0 if corruption == "zoom" else i)
        corrupted, new_intr = corrupt(corruption, image, level, rng, intrinsics)
        out.append(corrupted)
    return out, new_intr


def image_file_names(names: list[str]) -> list[str]:
    """PNG names for the frames: their own base names where those are unique, else the full names
    flattened ("seq-01/frame-000000.color.jpg" -> "seq-01_frame-000000.color.png")."""
    base = [Path(n).name for n in names]
    flat = base if len(set(base)) == len(base) else [n.replace("/", "_") for n in names]
    return [str(Path(n).with_suffix(".png")) for n in flat]


def transforms_json(
    dataset: Dataset, file_paths: list[str], intrinsics: Intrinsics | None, extra: dict
) -> dict:
    meta: dict = {}
    if intrinsics is not None:
        distortion = dataset_camera(dataset).distortion
        meta = {
            "camera_model": "OPENCV" if any(distortion) else "PINHOLE",
            "fl_x": intrinsics.fx,
            "fl_y": intrinsics.fy,
            "cx": intrinsics.cx,
            "cy": intrinsics.cy,
            "w": intrinsics.width,
            "h": intrinsics.height,
        }
        if any(distortion):
            meta.update(dict(zip(("k1", "k2", "p1", "p2"), distortion)))
    frames = [
        {"file_path": path, "transform_matrix": pose_to_nerfstudio(f.pose).tolist(), "original_name": f.name}
        for path, f in zip(file_paths, dataset.frames)
    ]
    return {**meta, **extra, "frames": frames, "train_filenames": [], "test_filenames": file_paths}


def write_image_folder(
    folder: Path, dataset: Dataset, images: list[np.ndarray], intrinsics: Intrinsics | None, extra: dict
) -> None:
    (folder / "images").mkdir(parents=True)
    paths = [f"images/{n}" for n in image_file_names([f.name for f in dataset.frames])]
    for path, image in zip(paths, images):
        if not cv2.imwrite(str(folder / path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
            raise output_error(folder / path, RuntimeError("cv2.imwrite failed"))
    (folder / "transforms.json").write_text(
        json.dumps(transforms_json(dataset, paths, intrinsics, extra), indent=1)
    )


def make_clips(
    dataset: Dataset,
    out: str | Path,
    corruptions: list[str],
    levels: list[int],
    seed: int = 0,
    fps: float = 10.0,
    video: bool = True,
    images: bool = True,
    clean: bool = False,
) -> list[dict]:
    """Write the clips; each appears whole (written to a temporary name, then renamed)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    source = [load_rgb(f.image_path) for f in dataset.frames]
    numbers = frame_numbers([f.name for f in dataset.frames])
    if corruptions:
        save_grid(source[len(source) // 2], out / "grid.png", corruptions, seed)
    jobs = ([(CLEAN, 0)] if clean else []) + [(c, s) for c in corruptions for s in levels]
    written = []
    for corruption, level in progress(jobs, desc="clips"):
        frames, intr = corrupt_clip(source, corruption, level, seed, dataset.intrinsics)
        name = CLEAN if corruption == CLEAN else f"{corruption}_{level}"
        extra = {
            "corruption": corruption,
            "severity": level,
            "seed": seed,
            "source": str(dataset.root),
            "source_split": dataset.split,
            "fps": fps,
        }
        entry = {"name": name, **extra, "frames": len(frames)}
        tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=out))
        try:
            if images:
                write_image_folder(tmp / name, dataset, frames, intr, extra)
                _replace(tmp / name, out / name)
                entry["images"] = str(out / name)
            if video:
                write_video(tmp / f"{name}.mp4", frames, fps, numbers - numbers[0])
                _replace(tmp / f"{name}.mp4", out / f"{name}.mp4")
                entry["video"] = str(out / f"{name}.mp4")
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        written.append(entry)
    write_text_atomic(out / "clips.json", json.dumps(written, indent=1))
    return written


def _replace(src: Path, dst: Path) -> None:
    if dst.is_dir():
        shutil.rmtree(dst)
    elif dst.exists():
        dst.unlink()
    src.rename(dst)
