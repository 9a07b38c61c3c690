"""The per-frame loop: source -> preprocess -> model -> refine -> filter -> sinks, each stage timed.

Preprocessing and inference are the evaluation's own: each frame is one ``Predictor.predict_center`` call,
whose ``Prediction`` carries the pose, the feature and the preprocess and model times (tests/test_run.py
checks that the poses equal reloc.evaluate's), whatever backend runs the model.

Offline, two threads: the reader decodes, preprocesses and runs the model one frame ahead of the main
thread, which refines, filters and records (ONNX Runtime, torch, PyAV and OpenCV release the GIL, so on
two cores the model overlaps the refinement). Each frame's result does not depend on that overlap.

Live (``live=True``): the reader delivers the frames at their own times (a file is paced) and keeps only
the newest; the main thread runs the model on it (a model thread of its own was slower on two cores:
docs/experiments.md), the refiner's map localisation runs in its own worker and is never waited for, and
a late map answer is fused at its own time (``ReplayingFilter``). A frame that arrives while the main
thread is busy is dropped and counted (``StreamResult.late_dropped``).
"""

from __future__ import annotations

import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Self

import numpy as np

from reloc.geometry import Pose, position_error, rotation_error_deg
from reloc.log import logger, progress
from reloc.posenet.predict import Prediction, Predictor
from reloc.stream.pose_filter import FeatureConfidence, FilterConfig, PoseFilter, ReplayingFilter
from reloc.stream.pose_filter import posenet_noise as noise_of
from reloc.stream.prefetch import NewestOnly, Prefetcher
from reloc.stream.recording import Recorder, RecordingWriteError
from reloc.stream.refine import Refiner
from reloc.stream.sources import Source, SourceFrame, paced
from reloc.stream.timing import StageTimer

# the signals that stop a stream, and what a second one does: interrupt at once
STOP_SIGNALS = {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: signal.SIG_DFL}


class DeferredInterrupt:
    """Ctrl-C, and SIGTERM (``kill``, ``docker stop``, systemd stopping a camera service), take effect
    between frames, so that every frame is either fully recorded and counted or not at all (an interrupt
    between logging a frame's image and counting it left them out of step) and the stream ends as at the
    end of its input: recording closed, summary and trajectory written. A second signal interrupts at once."""

    def __enter__(self) -> Self:
        self.requested = False
        self._previous = {}
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._request) for s in STOP_SIGNALS}
        return self

    def _request(self, signum, frame) -> None:
        self.requested = True
        for s, handler in STOP_SIGNALS.items():
            signal.signal(s, handler)

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)


class FrameRecord:
    """What the loop keeps of a processed frame (no pixels). Its poses are packed into one small array:
    a long stream keeps a record per frame, and five Pose objects a frame cost about 1 KB each minute
    of video at 30 fps would keep for good."""

    __slots__ = ("_poses", "filter_status", "index", "inliers", "name", "new_segment", "source", "time_s")
    POSES = ("raw", "filtered", "truth", "refined", "posenet_filtered")

    def __init__(self, index: int, time_s: float, name: str, raw: Pose, filtered: Pose | None, truth: Pose | None,
                 filter_status: str | None, new_segment: bool, refined: Pose | None = None,
                 source: str = "posenet", inliers: int = 0, posenet_filtered: Pose | None = None):
        """``new_segment``: first frame after a gap (or the first frame), where trajectories break;
        ``refined``: the refiner's pose (PoseNet's own where refinement failed; None: refinement off);
        ``source``: where it came from ("map", "tracked", "posenet"); ``posenet_filtered``: PoseNet alone
        through its own filter (with refinement on)."""
        self.index, self.time_s, self.name = index, time_s, name
        self.filter_status, self.new_segment, self.source, self.inliers = filter_status, new_segment, source, inliers
        self._poses = np.full((len(self.POSES), 7), np.nan)
        for row, pose in enumerate((raw, filtered, truth, refined, posenet_filtered)):
            if pose is not None:
                self._poses[row] = np.concatenate([pose.position, pose.quaternion])

    def _pose(self, row: int) -> Pose | None:
        values = self._poses[row]
        return None if np.isnan(values[0]) else Pose(values[:3], values[3:])

    raw = property(lambda self: self._pose(0))
    filtered = property(lambda self: self._pose(1))
    truth = property(lambda self: self._pose(2))
    refined = property(lambda self: self._pose(3))
    posenet_filtered = property(lambda self: self._pose(4))


@dataclass
class StreamResult:
    records: list[FrameRecord] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)  # one warning per skipped frame
    wall_s: float = 0.0
    interrupted: bool = False
    write_error: str | None = None  # the recording could not be written on: the stream stopped there
    timer: StageTimer = field(default_factory=StageTimer)
    late_dropped: list[tuple[int, float]] = field(default_factory=list)  # live: (index, time) of frames lost
    map_fix_age_ms: list[float] = field(default_factory=list)  # per output pose resting on a map answer
    map_failures: dict[str, int] = field(default_factory=dict)  # failed map localisations by cause


def frame_errors(truth: Pose | None, **poses: Pose | None) -> dict[str, float]:
    """{"position/<kind>": error, "rotation/<kind>": degrees} for each pose given (e.g. raw=..., filtered=...)."""
    if truth is None:
        return {}
    errors = {}
    for kind, pose in poses.items():
        if pose is not None:
            errors[f"position/{kind}"] = position_error(pose, truth)
            errors[f"rotation/{kind}"] = rotation_error_deg(pose, truth)
    return errors


class StreamLoop:
    def __init__(self, predictor: Predictor, pose_filter: PoseFilter | None = None, recorder: Recorder | None = None,
                 confidence: FeatureConfidence | None = None, refiner: Refiner | None = None,
                 posenet_filter: PoseFilter | None = None, live: bool = False):
        """``refiner``: map localisation and tracking after the model; ``posenet_filter``: with it, a second
        filter that sees PoseNet alone, so one run reports the fused and the PoseNet-only output; ``live``:
        see the module docstring (the refiner then answers late: ``RefineConfig(live=True)``)."""
        self.predictor = predictor
        self.live = live
        self.pose_filter = ReplayingFilter(pose_filter) if live and pose_filter is not None else pose_filter
        self.refiner = refiner
        self.posenet_filter = posenet_filter
        self.confidence = confidence  # scales the filter's measurement noise per frame
        self.recorder = recorder

    def run(self, source: Source, every: int = 1) -> StreamResult:
        """Process every frame of ``source``. Ctrl-C ends the stream early (``result.interrupted``), so does
        a recording that cannot be written on (``result.write_error``); any other exception propagates once
        the source is closed (the caller closes the recorder)."""
        result = StreamResult()
        self.predictor.warm_up()
        if self.live:
            frames = NewestOnly(source if source.realtime else paced(source), lambda f: (f.index, f.time_s))
        else:
            frames = Prefetcher(self._predicted(source))
        bar = progress(total=source.length, desc="streaming", unit="frame", leave=False)
        gap_s = FilterConfig.max_gap_frames * every / source.fps
        previous_time = None
        start = time.perf_counter()
        try:
            iterator = iter(frames)
            with DeferredInterrupt() as interrupt:
                while not interrupt.requested:
                    t0 = time.perf_counter()
                    frame, prediction = next(iterator, (None, None)) if not self.live else self._newest(iterator)
                    if frame is None:
                        break
                    bar.update(1)
                    if self.live:
                        self._count_dropped(frames.dropped, result)
                    if prediction is None:
                        result.dropped.append(f"skipped frame {frame.index}: {frame.error}")
                        self._warn(result.dropped[-1], frame)
                        continue
                    new_segment = previous_time is None or not (0 < frame.time_s - previous_time <= gap_s)
                    previous_time = frame.time_s
                    self._process(frame, prediction, new_segment, source, result, t0)
            result.interrupted = interrupt.requested
        except KeyboardInterrupt:  # a second Ctrl-C, or one outside the main thread
            result.interrupted = True
        except RecordingWriteError as e:
            result.write_error = str(e)
        finally:
            result.wall_s = time.perf_counter() - start
            bar.close()
            frames.close()
            if self.live:
                self._count_dropped(frames.dropped, result)
            if self.refiner is not None:
                result.map_failures = dict(self.refiner.failures.most_common())
            source.close()
        return result

    def _newest(self, frames) -> tuple[SourceFrame | None, Prediction | None]:
        """Live: the newest frame and its prediction, made here (a dropped frame costs no inference)."""
        frame = next(frames, None)
        return frame, None if frame is None else self._predict(frame)

    def _count_dropped(self, dropped: list[tuple[int, float]], result: StreamResult) -> None:
        """Live: the frames the reader dropped since the last call, in the result and the recording."""
        for index, time_s in dropped[len(result.late_dropped):]:
            result.late_dropped.append((index, time_s))
            if self.recorder is not None:
                self.recorder.warn(f"frame {index} dropped: it arrived while an earlier frame was processed",
                                   index, time_s)

    def _predicted(self, frames: Source):
        """(frame, PoseNet's prediction), or (frame, None) for a frame that could not be read."""
        for frame in frames:
            yield frame, self._predict(frame)

    def _predict(self, frame: SourceFrame) -> Prediction | None:
        return None if frame.rgb is None else self.predictor.predict_center([frame.rgb])[0]

    def _warn(self, message: str, frame: SourceFrame) -> None:
        logger(__name__).warning(message)
        if self.recorder is not None:
            self.recorder.warn(message, frame.index, frame.time_s)

    def _process(self, frame: SourceFrame, prediction: Prediction, new_segment: bool, source: Source,
                 result: StreamResult, t0: float) -> None:
        timer = result.timer
        timer.add("decode", frame.decode_ms)
        timer.add("preprocess", prediction.timings["preprocess"])
        timer.add("model", prediction.timings["model"])
        raw = prediction.pose
        intrinsics = frame.intrinsics or source.intrinsics
        refined = None
        if self.refiner is not None:
            with timer.stage("refine"):
                refined = self.refiner.step(frame.rgb, raw, prediction.feature, new_segment, intrinsics,
                                            frame.time_s, frame.distortion)
        refined_pose = None if refined is None else refined.pose
        from_posenet = refined is None or refined.source == "posenet"
        filtered, status, posenet_filtered = None, None, None
        if self.pose_filter is not None:
            with timer.stage("filter"):
                posenet_noise = noise_of(self.pose_filter, prediction.confidence, prediction.feature, self.confidence)
                noise = posenet_noise if from_posenet else refined.noise
                if refined is not None and refined.late is not None and self.live:
                    self.pose_filter.late(refined.late.pose.pose, refined.late.time_s, refined.late.pose.noise)
                step = self.pose_filter.step(raw if refined is None else refined_pose, frame.time_s, noise=noise)
                if self.posenet_filter is not None:
                    posenet_filtered = self.posenet_filter.step(raw, frame.time_s, noise=posenet_noise).pose
            filtered, status = step.pose, step.status
            if status == "start" and not new_segment and from_posenet:
                self._warn(f"frame {frame.index}: filter restarted after {self.pose_filter.config.max_rejections} "
                           "improbable measurements in a row", frame)
        with timer.stage("record"):
            if self.recorder is not None:
                if new_segment:
                    self.recorder.break_trajectories()
                errors = frame_errors(frame.truth, raw=raw, refined=refined_pose, filtered=filtered)
                self.recorder.log_frame(frame.index, frame.time_s, frame.rgb, raw, filtered, frame.truth, errors,
                                        intrinsics)
                if refined is not None:
                    self.recorder.log_refinement(frame.index, frame.time_s, refined, frame.rgb.shape)
        timer.add("total", 1000 * (time.perf_counter() - (t0 if frame.arrival is None else frame.arrival)))
        latency, age = timer.next_frame(), None
        if refined is not None and refined.fix_time_s is not None:
            age = 1000 * (frame.time_s - refined.fix_time_s)
            result.map_fix_age_ms.append(age)
        if self.recorder is not None:
            self.recorder.log_latency(frame.index, frame.time_s, latency, age)
        result.records.append(FrameRecord(frame.index, frame.time_s, frame.name, raw, filtered, frame.truth,
                                          status, new_segment, refined_pose,
                                          "posenet" if refined is None else refined.source,
                                          0 if refined is None else refined.inliers, posenet_filtered))
