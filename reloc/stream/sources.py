"""Frame sources: a video file, a folder or glob of images, a dataset split (with ground truth), a camera.

Every source yields :class:`SourceFrame` in order, at the source's own pace, with the frame's index in
the source's own sequence and its time (a video's timestamps; for images ``index / fps``). A frame that
cannot be decoded is yielded with ``rgb=None`` and ``error`` set, so the pipeline can skip it and say so.

Videos are read with PyAV rather than OpenCV: it gives each frame's real timestamp, lets the decoder use
threads, and reports a bad packet as an exception we can catch and skip instead of ending the stream.
Cameras are read with OpenCV, which knows the platform's camera APIs.
"""

from __future__ import annotations

import glob
import itertools
import re
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from reloc.datasets import DatasetError, Intrinsics, detect_format, open_dataset, parse_dataset_spec
from reloc.errors import RelocError
from reloc.geometry import Pose
from reloc.posenet.preprocess import ImageReadError, load_rgb

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}
DEFAULT_IMAGE_FPS = 30.0  # frame rate assumed for image sequences (their time axis and the filter's dt)


class SourceError(RelocError):
    """A source that cannot be opened: missing file, not a video, empty folder, no camera."""


@dataclass
class SourceFrame:
    index: int  # position in the source's own sequence (video frame number, number in the file name)
    time_s: float  # the source's own time in seconds
    name: str
    rgb: np.ndarray | None  # RGB uint8 (H, W, 3); None when the frame could not be decoded
    error: str | None = None
    truth: Pose | None = None
    decode_ms: float = 0.0
    arrival: float | None = None  # live: time.perf_counter() when the frame became available
    # this frame's own lens, where it differs from frame to frame (a photo dataset): intrinsics, distortion
    intrinsics: Intrinsics | None = None
    distortion: np.ndarray | None = None


@dataclass(frozen=True)
class FrameNeeds:
    """The smallest frame every stage of a stream is served by, in pixels (0: no bound): the refiner's
    matching ``width``, the recording's ``long_side`` and PoseNet's ``short_side``. A larger frame holds
    nothing any stage uses, and decoding a 1920x1080 video straight to 640x360 (FFmpeg's area filter)
    costs less than converting it at full size (13.0 against 9.9 ms a frame, AMD EPYC, two threads)."""

    width: int = 0
    long_side: int = 0
    short_side: int = 0

    def size_for(self, width: int, height: int) -> tuple[int, int] | None:
        """(w, h) to decode a ``width`` x ``height`` frame at, or None for its own size."""
        scale = max(self.width / width, self.long_side / max(width, height), self.short_side / min(width, height))
        if scale >= 1:
            return None
        return max(1, round(width * scale)), max(1, round(height * scale))


class Source:
    """Base: ``description``, ``fps``, ``intrinsics`` (or None), ``has_truth``, ``length`` (or None)."""

    description = "source"
    fps = DEFAULT_IMAGE_FPS
    intrinsics: Intrinsics | None = None
    has_truth = False
    length: int | None = None
    realtime = False  # frames come at their own pace (a camera); files are paced in live mode

    def decode_within(self, needs: FrameNeeds | None) -> None:
        """Frames may come as small as ``needs`` allows (None: at their own size), where the source can
        shrink them while decoding (a video); other sources give them as they are."""

    def __iter__(self) -> Iterator[SourceFrame]:
        raise NotImplementedError

    def close(self) -> None:
        pass


def paced(frames: Iterable[SourceFrame]) -> Iterator[SourceFrame]:
    """The frames as a camera delivers them: each at its own time after the first (a file plays at its
    frame rate, its gaps included), stamped with its arrival. A frame decoded late arrives late."""
    start = None
    for frame in frames:
        if start is None:
            start = time.perf_counter() - frame.time_s
        delay = start + frame.time_s - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        frame.arrival = time.perf_counter()
        yield frame


# ----------------------------------------------------------------------------- image files
def sequence_indices(names: list[str]) -> list[int]:
    """Frame numbers from the last number in each file name (frame_00031.png -> 31), so that a gap in the
    numbering is a gap in time; the plain order when the names carry no unique increasing numbers."""
    numbers = [re.findall(r"\d+", Path(n).stem) for n in names]
    if all(numbers):
        idx = [int(n[-1]) for n in numbers]
        if all(b > a for a, b in itertools.pairwise(idx)):
            return idx
    return list(range(len(names)))


def _select(items: list, every: int, max_frames: int | None) -> list:
    items = items[::every]
    return items if max_frames is None else items[:max_frames]


class ImageFilesSource(Source):
    """Image files in name order; ``truths`` (same length) makes it a source with ground truth."""

    def __init__(self, paths: list[Path], description: str, fps: float = DEFAULT_IMAGE_FPS, every: int = 1,
                 max_frames: int | None = None, truths: list[Pose] | None = None,
                 intrinsics: Intrinsics | None = None, names: list[str] | None = None,
                 lenses: list[tuple[Intrinsics | None, np.ndarray | None]] | None = None):
        if not paths:
            raise SourceError(f"{description}: no images")
        names = names or [p.name for p in paths]
        rows = list(zip(paths, names, sequence_indices(names), truths or [None] * len(paths),
                        lenses or [(None, None)] * len(paths)))
        self.rows = _select(rows, every, max_frames)
        self.description = description
        self.fps = fps
        self.has_truth = truths is not None
        self.intrinsics = intrinsics
        self.length = len(self.rows)

    def __iter__(self) -> Iterator[SourceFrame]:
        for path, name, index, truth, (intrinsics, distortion) in self.rows:
            t0 = time.perf_counter()
            try:
                rgb, error = load_rgb(path), None
            except ImageReadError as e:
                rgb, error = None, str(e)
            ms = 1000 * (time.perf_counter() - t0)
            yield SourceFrame(index, index / self.fps, name, rgb, error, truth, ms, intrinsics=intrinsics,
                              distortion=distortion)


def image_folder_source(pattern: str, **kw) -> ImageFilesSource:
    """A folder (its image files) or a glob pattern."""
    path = Path(pattern)
    found = path.iterdir() if path.is_dir() else map(Path, glob.glob(pattern))
    files = sorted(p for p in found if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files and path.is_dir():
        hint = f"; it is a dataset: use {path}:test" if _is_dataset(path) else ""
        raise SourceError(f"{path}: no image files ({', '.join(sorted(IMAGE_SUFFIXES))}) in this folder{hint}")
    if not files:
        raise SourceError(f"{pattern}: no image files match")
    return ImageFilesSource(files, str(pattern), **kw)


def _is_dataset(path: Path) -> bool:
    try:
        detect_format(path)
        return True
    except DatasetError:
        return False


def dataset_source(spec: str, **kw) -> ImageFilesSource:
    """``DATASET:split``: the split's frames in name order, with their poses as ground truth."""
    root, split = parse_dataset_spec(spec)
    try:
        ds = open_dataset(root, split)
    except DatasetError as e:
        raise SourceError(str(e)) from None
    if not ds.frames:
        raise SourceError(f"{spec}: the {split!r} split has no frames")
    return ImageFilesSource([f.image_path for f in ds.frames], f"{root} [{split}]",
                            truths=[f.pose for f in ds.frames], intrinsics=ds.intrinsics,
                            names=[f.name for f in ds.frames],
                            lenses=[(f.intrinsics, f.distortion) for f in ds.frames], **kw)


# ----------------------------------------------------------------------------- video
class VideoSource(Source):
    def __init__(self, path: str | Path, every: int = 1, max_frames: int | None = None):
        import av

        self.path = Path(path)
        if not self.path.is_file():
            raise SourceError(f"video not found: {self.path}")
        try:
            self._container = av.open(str(self.path))
        except (av.FFmpegError, OSError, UnicodeDecodeError) as e:
            raise SourceError(f"cannot open {self.path} as a video ({_av_reason(e)})") from None
        if not self._container.streams.video:
            self._container.close()
            raise SourceError(f"{self.path} has no video stream")
        self._stream = self._container.streams.video[0]
        self._stream.thread_type = "AUTO"  # frame-parallel decoding where the codec allows it
        rate = self._stream.average_rate or self._stream.guessed_rate
        self.fps = float(rate) if rate else DEFAULT_IMAGE_FPS
        self.description = str(self.path)
        self.every, self.max_frames = every, max_frames
        self.needs: FrameNeeds | None = None  # None: every frame at its own size
        n = self._stream.frames
        self.length = None if not n else len(_select(range(n), every, max_frames))

    def __iter__(self) -> Iterator[SourceFrame]:
        import av

        index, kept = 0, 0
        packets = self._container.demux(self._stream)
        while self.max_frames is None or kept < self.max_frames:
            t0 = time.perf_counter()
            try:
                decoded = next(packets).decode()
            except StopIteration:
                return
            except av.FFmpegError as e:  # a damaged packet: report it as one unreadable frame, go on
                if index % self.every == 0:
                    kept += 1
                    yield SourceFrame(index, index / self.fps, f"frame {index}", None,
                                      f"{self.path}: frame {index} cannot be decoded ({_av_reason(e)})")
                index += 1
                continue
            for frame in decoded:
                if index % self.every == 0 and (self.max_frames is None or kept < self.max_frames):
                    rgb = self._rgb(frame)
                    t = float(frame.time) if frame.time is not None else index / self.fps
                    kept += 1
                    yield SourceFrame(index, t, f"frame {index}", rgb,
                                      decode_ms=1000 * (time.perf_counter() - t0))
                index += 1
                t0 = time.perf_counter()

    def decode_within(self, needs: FrameNeeds | None) -> None:
        self.needs = needs

    def _rgb(self, frame) -> np.ndarray:
        size = None if self.needs is None else self.needs.size_for(frame.width, frame.height)
        if size is None:
            return frame.to_ndarray(format="rgb24")
        return frame.reformat(width=size[0], height=size[1], format="rgb24", interpolation="AREA").to_ndarray()

    def close(self) -> None:
        self._container.close()


def _av_reason(e: Exception) -> str:
    text = getattr(e, "strerror", None) or str(e)
    return text.splitlines()[0] if text else type(e).__name__


# ----------------------------------------------------------------------------- camera
class CameraSource(Source):
    """A live camera through OpenCV; frames come at the camera's rate (the driver drops what we miss)."""

    realtime = True

    def __init__(self, index: int, every: int = 1, max_frames: int | None = None):
        import cv2

        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)  # our one error line, not OpenCV's
        try:
            self._cap = cv2.VideoCapture(index)
        finally:
            cv2.utils.logging.setLogLevel(level)
        if not self._cap.isOpened():
            raise SourceError(f"cannot open camera {index}")
        self.fps = self._cap.get(cv2.CAP_PROP_FPS) or DEFAULT_IMAGE_FPS
        self.description = f"camera {index}"
        self.every, self.max_frames = every, max_frames

    def __iter__(self) -> Iterator[SourceFrame]:
        import cv2

        start, index, kept = time.monotonic(), 0, 0
        while self.max_frames is None or kept < self.max_frames:
            t0 = time.perf_counter()
            ok, bgr = self._cap.read()
            if not ok:
                return
            if index % self.every == 0:
                kept += 1
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                yield SourceFrame(index, time.monotonic() - start, f"frame {index}", rgb,
                                  decode_ms=1000 * (time.perf_counter() - t0), arrival=t0)
            index += 1

    def close(self) -> None:
        self._cap.release()


# ----------------------------------------------------------------------------- dispatch
def open_source(spec: str | None, camera: int | None = None, every: int = 1, max_frames: int | None = None,
                fps: float | None = None) -> Source:
    """``spec`` is a video file, an image file, folder or glob, or ``DATASET:split``; or ``camera`` = index."""
    if every < 1:
        raise SourceError(f"--every must be at least 1, got {every}")
    if max_frames is not None and max_frames < 1:
        raise SourceError(f"--max-frames must be at least 1, got {max_frames}")
    if fps is not None and not fps > 0:  # 0 used to become the default silently
        raise SourceError(f"--fps must be > 0, got {fps:g}")
    if camera is not None:
        return CameraSource(camera, every, max_frames)
    if not spec:
        raise SourceError("no source given")
    image_kw = {"every": every, "max_frames": max_frames, "fps": DEFAULT_IMAGE_FPS if fps is None else fps}
    _, split = parse_dataset_spec(spec, default_split="")
    if split:
        return dataset_source(spec, **image_kw)
    path = Path(spec)
    if path.is_file():
        if path.suffix.lower() in IMAGE_SUFFIXES:
            return ImageFilesSource([path], str(path), **image_kw)
        return VideoSource(path, every, max_frames)
    if path.is_dir() or glob.has_magic(spec):
        return image_folder_source(spec, **image_kw)
    raise SourceError(f"source not found: {spec} (expected a video, an image folder or glob, DATASET:test, "
                      "or --camera N)")
