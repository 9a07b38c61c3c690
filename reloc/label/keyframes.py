"""Pick the frames that structure from motion gets: the sharpest frame of each sampling window of a
video, or every image of a folder, in order.

Sharpness is the variance of the Laplacian of the grey image (high when edges are crisp, low when motion
blur smears them), measured at a fixed small width so that it compares frames, not resolutions.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from reloc.errors import RelocError
from reloc.stream.sources import IMAGE_SUFFIXES, SourceError, SourceFrame, VideoSource

SHARPNESS_WIDTH = 480


class KeyframeError(RelocError):
    """Input that yields no usable frames: missing, unreadable, empty, or a camera that never moves."""


@dataclass
class Keyframe:
    index: int  # frame number in the video (or position in the folder)
    sharpness: float
    rgb: np.ndarray
    source_name: str = ""  # for image folders: the image's name in the dataset (``dataset_names``)


def sharpness(rgb: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image, at SHARPNESS_WIDTH pixels wide."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    h, w = grey.shape
    if w > SHARPNESS_WIDTH:
        grey = cv2.resize(grey, (SHARPNESS_WIDTH, max(1, round(h * SHARPNESS_WIDTH / w))),
                          interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def sharpest_per_window(frames: Iterable[SourceFrame], fps: float) -> Iterator[Keyframe]:
    """Split the video time into windows of 1/fps seconds and keep the sharpest frame of each.
    Undecodable frames are skipped. Holds one candidate frame in memory at a time."""
    best: Keyframe | None = None
    window = None
    for frame in frames:
        if frame.rgb is None:
            continue
        w = int(np.floor(frame.time_s * fps + 1e-6))
        if w != window and best is not None:
            yield best
            best = None
        window = w
        s = sharpness(frame.rgb)
        if best is None or s > best.sharpness:
            best = Keyframe(frame.index, s, frame.rgb)
    if best is not None:
        yield best


def sharpest_in_ranges(path: Path, ranges: list[tuple[int, int]]) -> list[Keyframe]:
    """The sharpest frame of each (first, last) range of video frame numbers (inclusive, disjoint), in
    one pass over the video: the frames a densified stretch adds between two keyframes. Ranges without a
    decodable frame give none."""
    best: dict[int, Keyframe] = {}
    starts = sorted(ranges)
    if not starts:
        return []
    try:
        video = VideoSource(path)
    except SourceError as e:
        raise KeyframeError(str(e)) from None
    try:
        k = 0
        for frame in video:
            while k < len(starts) and frame.index > starts[k][1]:
                k += 1
            if k == len(starts):
                break
            if frame.rgb is None or frame.index < starts[k][0]:
                continue
            s = sharpness(frame.rgb)
            if k not in best or s > best[k].sharpness:
                best[k] = Keyframe(frame.index, s, frame.rgb)
    finally:
        video.close()
    return [best[k] for k in sorted(best)]


def natural_key(name: str) -> list:
    """frame_2 before frame_10."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def dataset_names(images: list[Path]) -> list[str]:
    """The name each photo gets in the dataset: its file name, with each run of white space made one "_",
    and "_2", "_3", ... added where another photo has that name already. COLMAP's pair lists and the
    dataset's pose lists separate their fields by spaces: "IMG (1).jpg" would be cut in two there, and
    COLMAP drops such a pair with a log line only (lab_room's nine "6_21 (k).jpg" were never matched)."""
    taken = {p.name for p in images if not re.search(r"\s", p.name)}
    names = []
    for path in images:
        name = path.name
        if re.search(r"\s", name):
            stem, suffix = re.sub(r"\s+", "_", path.stem), re.sub(r"\s+", "_", path.suffix)
            name, k = stem + suffix, 1
            while name in taken:
                k += 1
                name = f"{stem}_{k}{suffix}"
            taken.add(name)
        names.append(name)
    return names


def names_in_dataset(folder: Path) -> dict[str, str]:
    """{file name: name in the dataset} of every photo of ``folder`` (``dataset_names``)."""
    images = folder_images(folder)
    return {p.name: n for p, n in zip(images, dataset_names(images))}


def folder_images(folder: Path) -> list[Path]:
    """The images of a folder, in natural name order (an image folder is taken as already sampled)."""
    return sorted((p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES),
                  key=lambda p: natural_key(p.name))


def folder_keyframes(images: list[Path]) -> Iterator[Keyframe]:
    for i, (path, name) in enumerate(zip(images, dataset_names(images))):
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise KeyframeError(f"cannot decode image: {path}")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        yield Keyframe(i, sharpness(rgb), rgb, name)


def video_keyframes(path: Path, fps: float) -> tuple[Iterator[Keyframe], int | None]:
    """The sharpest frame per 1/fps window of a video, and how many keyframes to expect (or None)."""
    try:
        video = VideoSource(path)
    except SourceError as e:
        raise KeyframeError(str(e)) from None
    duration = video.length / video.fps if video.length and video.fps else None
    expected = int(np.ceil(duration * fps)) if duration else None
    if video.fps and fps >= video.fps:
        expected = video.length

    def frames() -> Iterator[Keyframe]:
        try:
            yield from sharpest_per_window(video, fps)
        finally:
            video.close()

    return frames(), expected


def keyframes(path: Path, fps: float) -> tuple[Iterator[Keyframe], int | None]:
    """Frames of a video (sampled at ``fps``) or of an image folder (all of them, in natural name order:
    an image folder is taken as already sampled), with a count hint. ``path`` exists (``reloc.label``
    checks)."""
    path = Path(path)
    if not path.is_dir():
        return video_keyframes(path, fps)
    images = folder_images(path)
    if not images:
        raise KeyframeError(f"{path}: no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
    return folder_keyframes(images), len(images)


def thumbnail(rgb: np.ndarray, width: int = 64) -> np.ndarray:
    h, w = rgb.shape[:2]
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    small = cv2.resize(grey, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
    return small.astype(np.float32)


def count_distinct(thumbnails: list[np.ndarray], threshold: float = 2.0) -> int:
    """Frames that differ from the last distinct one by more than ``threshold`` grey levels on average:
    a video of one repeated frame has one."""
    if not thumbnails:
        return 0
    distinct, last = 1, thumbnails[0]
    for t in thumbnails[1:]:
        if t.shape != last.shape or float(np.abs(t - last).mean()) > threshold:
            distinct, last = distinct + 1, t
    return distinct
