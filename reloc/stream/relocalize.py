"""The stream's library entry point (``python -m reloc.run`` is its command line): ``run`` streams a source
through a checkpoint (PoseNet -> map refinement -> Kalman filter -> recording, trajectory, summary),
``run_and_report`` runs it and prints what a user reads.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import torch

from reloc.posenet.checkpoint import Checkpoint
from reloc.posenet.predict import Predictor
from reloc.stream.loop import StreamLoop, StreamResult
from reloc.stream.map_store import Map, map_folder_for
from reloc.stream.memory import keep_frame_buffers_out_of_the_heap
from reloc.stream.pose_filter import FeatureConfidence, FilterConfig, PoseFilter, typical_motion
from reloc.stream.recording import RECORD_SIZE, Recorder, RecordingWriteError, Scene
from reloc.stream.refine import RefineConfig, Refiner
from reloc.stream.sources import FrameNeeds, Source
from reloc.stream.summary import build_summary, format_summary, write_summary
from reloc.stream.timing import streaming_threads
from reloc.stream.tum import write_tum


@dataclass
class RunOptions:
    filter: str = "kalman"
    out: Path | None = None  # the recording (.rrd); None: none written
    viewer: str | None = None  # also stream live: reloc.stream.recording.VIEWERS (spawn, connect, serve)
    viewer_url: str | None = None  # the running viewer for viewer="connect" (default: Rerun's local one)
    trajectory: Path | None = None
    summary: Path | None = None
    every: int = 1
    bf16: bool = False
    jpeg_quality: int = 75
    filter_overrides: dict | None = None
    threads: int = 0  # threads for the model; 0 = streaming_threads() (all cores but one)
    backend: str = "auto"  # reloc.posenet.predict.BACKENDS
    device: str = "cpu"  # reloc.posenet.device: where PoseNet runs
    record_size: int = RECORD_SIZE  # long side of the recorded images (px); 0 = as decoded
    map: Map | None = None  # refine PoseNet against this map (map localisation + tracking); None: PoseNet only
    refine_config: RefineConfig = field(default_factory=RefineConfig)
    live: bool = False  # frames at their own times, the newest only; map answers never waited for
    latency_frames: int = 0  # offline: map answers taken up exactly this many frames later (0: at once)


def scene_of(ckpt: Checkpoint) -> Scene:
    extent = float(ckpt.meta.get("scene", {}).get("extent", 1.0)) or 1.0
    return Scene(ckpt.train_positions, ckpt.train_quaternions, ckpt.intrinsics, extent, ckpt.meta.get("units", "units"))


def make_filter(ckpt: Checkpoint, source: Source, every: int, overrides: dict | None) -> PoseFilter:
    """Noise levels from the scene's extent and the rate at which frames reach the filter."""
    extent = scene_of(ckpt).extent
    motion = typical_motion(ckpt.train_positions, ckpt.train_quaternions, extent, source.fps)
    return PoseFilter(FilterConfig.for_scene(extent, source.fps / every, motion, **(overrides or {})))


def make_confidence(ckpt: Checkpoint) -> FeatureConfidence | None:
    """Per-frame trust from the feature distance to the training images (checkpoints store their features)."""
    if ckpt.train_features is None or len(ckpt.train_features) < 2:
        return None
    return FeatureConfidence(ckpt.train_features)


def frame_needs(predictor: Predictor, refiner: Refiner | None, recorder: Recorder | None) -> FrameNeeds | None:
    """The smallest frame each stage is served by (a larger video frame is shrunk while it is decoded);
    None where the recording keeps the frames as decoded (``record_size`` 0)."""
    if recorder is not None and recorder.record_size <= 0:
        return None
    return FrameNeeds(width=0 if refiner is None else refiner.localizer.working_width,
                      long_side=0 if recorder is None else recorder.record_size,
                      short_side=predictor.preprocessor.config.short_side)


def run(ckpt: Checkpoint, source: Source, opts: RunOptions, model_name: str = "") -> tuple[dict, int]:
    """Stream ``source`` through the checkpoint; returns the summary and the exit code.
    The recording is closed (complete and verifiable) whatever happens during the stream."""
    threads = opts.threads or streaming_threads()
    torch.set_num_threads(threads)  # also for the demo and the benchmarks
    keep_frame_buffers_out_of_the_heap()  # resident memory stays flat over hours of video
    predictor = Predictor.from_checkpoint(ckpt, opts.bf16, opts.backend, model_name or None,
                                          threads, opts.device)  # as reloc.evaluate builds it
    scene = scene_of(ckpt)
    kalman = opts.filter == "kalman"
    pose_filter = make_filter(ckpt, source, opts.every, opts.filter_overrides) if kalman else None
    refine_config = replace(opts.refine_config, live=opts.live, latency_frames=opts.latency_frames)
    refiner = None if opts.map is None else Refiner(opts.map, scene.extent, refine_config)
    posenet_filter = make_filter(ckpt, source, opts.every, opts.filter_overrides) if kalman and refiner else None
    recorder = None
    if opts.out is not None or opts.viewer is not None:
        recorder = Recorder(opts.out, scene, source.has_truth, viewer=opts.viewer, url=opts.viewer_url,
                            jpeg_quality=opts.jpeg_quality, name=source.description, fps=source.fps / opts.every,
                            record_size=opts.record_size, refine=refiner is not None)
    source.decode_within(frame_needs(predictor, refiner, recorder))
    confidence = make_confidence(ckpt) if pose_filter is not None else None
    loop = StreamLoop(predictor, pose_filter, recorder, confidence=confidence,
                      refiner=refiner, posenet_filter=posenet_filter, live=opts.live)
    result, unwritable = StreamResult(), None
    opencv_threads = cv2.getNumThreads()
    if opts.live:  # the map worker's SIFT on one core, the frame loop on the other: fewer late frames
        cv2.setNumThreads(1)
    try:
        result = loop.run(source, opts.every)
    finally:
        cv2.setNumThreads(opencv_threads)
        if refiner is not None:
            refiner.close()
        if recorder is not None:
            try:
                recorder.info(f"{len(result.records)} frames, {len(result.dropped)} dropped"
                              + (", interrupted" if result.interrupted else ""))
                recorder.close()
            except RecordingWriteError as e:  # e.g. its folder was removed: the poses are still written
                unwritable = str(e)
    trajectory = None
    if opts.trajectory is not None:
        poses = [r.filtered or r.refined or r.raw for r in result.records]
        trajectory = write_tum(opts.trajectory, [r.time_s for r in result.records], poses)
    summary = build_summary(result, source.description, model_name, scene.units, opts.filter,
                            opts.out, trajectory, refine="none" if refiner is None else "map", live=opts.live)
    if opts.summary is not None:
        write_summary(opts.summary, summary)
    if unwritable is not None:
        raise RecordingWriteError(unwritable + (f"; the poses are in {trajectory}" if trajectory else ""))
    if result.write_error is not None:  # the recording and poses up to the failure are kept above: then fail
        kept = [f"the frames before it are in {opts.out}"] + ([f"their poses in {trajectory}"] if trajectory else [])
        raise RecordingWriteError(f"{result.write_error}; {', '.join(kept)}")
    return summary, 130 if result.interrupted else 0



def load_map(model: str, folder: str | None, refine: str | None) -> Map | None:
    """The model's map when refinement is on: asked for (--refine map or --map), or found beside the model."""
    if refine == "none":
        return None
    path = Path(folder) if folder else map_folder_for(model)
    if refine is None and folder is None and not path.exists():
        return None  # a model without a map: PoseNet only
    return Map.load(path, model)


def run_and_report(ckpt: Checkpoint, source: Source, opts: RunOptions, model_name: str) -> int:
    """Run, print the summary and where the outputs are; a failure mid-stream is one line on stderr."""
    try:
        summary, code = run(ckpt, source, opts, model_name)
    except Exception as e:  # run() has closed the recording: the error line says where it is
        if opts.out is not None and opts.out.exists() and not isinstance(e, RecordingWriteError):
            e.add_note(f"the recording up to the failure is in {opts.out}")
        raise
    print(format_summary(summary))
    for what, path in (("trajectory", summary["trajectory"]), ("summary", opts.summary)):
        if path:
            print(f"wrote {what} {path}")
    if opts.out is not None:
        print(f"wrote {opts.out}; open it with: rerun {opts.out}")
    return code


