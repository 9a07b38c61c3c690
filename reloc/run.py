"""Relocalize every frame of a video, image folder, dataset split or camera and record it for Rerun.

    python -m reloc.run SOURCE --model runs/NAME/model.pt [--filter kalman|none] [--out recordings/NAME.rrd]
                        [--spawn] [--trajectory out.txt] [--summary out.json]
    python -m reloc.run                 the demo: a synthetic scene, a model trained on it (cached), its test
                                        video streamed to recordings/demo.rrd

SOURCE is a video file (mp4, avi, mov, mkv, ...), an image file, folder or glob ("frames/*.png"), a dataset
split (DATASET:test, whose poses are the ground truth), or use --camera N. Open the recording with
``rerun recordings/NAME.rrd``.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import torch

from reloc.checkpoint import Checkpoint, CheckpointError, load_checkpoint
from reloc.cli import int_range, non_negative_int, positive_float, positive_int, run_main
from reloc.filter import FeatureConfidence, FilterConfig, PoseFilter, typical_motion
from reloc.map import Map, MapError, map_folder_for
from reloc.predict import BACKEND_HELP, BACKENDS, Predictor
from reloc.recording import RECORD_SIZE, Recorder, Scene
from reloc.refine import Refiner
from reloc.stream.loop import StreamLoop, StreamResult
from reloc.stream.memory import keep_frame_buffers_out_of_the_heap
from reloc.stream.sources import Source, SourceError, open_source
from reloc.stream.summary import build_summary, format_summary, write_summary
from reloc.stream.timing import streaming_threads
from reloc.stream.tum import WithGroundTruth, read_tum, write_tum


@dataclass
class RunOptions:
    filter: str = "kalman"
    out: Path | None = None
    spawn: bool = False
    trajectory: Path | None = None
    summary: Path | None = None
    every: int = 1
    bf16: bool = False
    jpeg_quality: int = 75
    quiet: bool = False
    filter_overrides: dict | None = None
    threads: int = 0  # threads for the model; 0 = streaming_threads() (all cores but one)
    backend: str = "auto"  # reloc.predict.BACKENDS
    record_size: int = RECORD_SIZE  # long side of the recorded images (px); 0 = as decoded
    map: Map | None = None  # refine PoseNet against this map (map localisation + tracking); None: PoseNet only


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


def default_output(spec: str | None, camera: int | None) -> Path:
    if camera is not None:
        return Path("recordings") / f"camera{camera}.rrd"
    name = Path(spec.rstrip("/").split(":")[0]).stem if spec else "run"
    return Path("recordings") / f"{''.join(c if c.isalnum() or c in '-_' else '_' for c in name) or 'run'}.rrd"


def run(ckpt: Checkpoint, source: Source, opts: RunOptions, model_name: str = "") -> tuple[dict, int]:
    """Stream ``source`` through the checkpoint; returns the summary and the exit code.
    The recording is closed (complete and verifiable) whatever happens during the stream."""
    threads = opts.threads or streaming_threads()
    torch.set_num_threads(threads)  # also for the demo and the benchmarks
    keep_frame_buffers_out_of_the_heap()  # resident memory stays flat over hours of video
    predictor = Predictor.from_checkpoint(ckpt, opts.bf16, opts.backend, model_name or None, threads,
                                          quiet=opts.quiet)  # as reloc.evaluate builds it
    scene = scene_of(ckpt)
    kalman = opts.filter == "kalman"
    pose_filter = make_filter(ckpt, source, opts.every, opts.filter_overrides) if kalman else None
    refiner = None if opts.map is None else Refiner(opts.map, scene.extent)
    posenet_filter = make_filter(ckpt, source, opts.every, opts.filter_overrides) if kalman and refiner else None
    recorder = None
    if opts.out is not None or opts.spawn:
        recorder = Recorder(opts.out, scene, source.has_truth, spawn=opts.spawn,
                            jpeg_quality=opts.jpeg_quality, name=source.description, fps=source.fps / opts.every,
                            record_size=opts.record_size, refine=refiner is not None)
    confidence = make_confidence(ckpt) if pose_filter is not None else None
    loop = StreamLoop(predictor, pose_filter, recorder, progress=not opts.quiet, confidence=confidence,
                      refiner=refiner, posenet_filter=posenet_filter)
    result = StreamResult()
    try:
        result = loop.run(source, opts.every)
    finally:
        if refiner is not None:
            refiner.close()
        if recorder is not None:
            recorder.info(f"{len(result.records)} frames, {len(result.dropped)} dropped"
                          + (", interrupted" if result.interrupted else ""))
            recorder.close()
    trajectory = None
    if opts.trajectory is not None:
        poses = [r.filtered or r.refined or r.raw for r in result.records]
        trajectory = write_tum(opts.trajectory, [r.time_s for r in result.records], poses)
    summary = build_summary(result, source.description, model_name, scene.units, opts.filter,
                            opts.out, trajectory, refine="none" if refiner is None else "map")
    if opts.summary is not None:
        write_summary(opts.summary, summary)
    return summary, 130 if result.interrupted else 0


# ----------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m reloc.run", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source", nargs="?",
                   help="video, image file/folder/glob, or DATASET:split (none: the demo)")
    p.add_argument("--camera", type=non_negative_int, metavar="N", help="read camera N instead of SOURCE")
    p.add_argument("--model", help="checkpoint written by reloc.train (model.pt)")
    p.add_argument("--filter", choices=("kalman", "none"), default="kalman",
                   help="smooth the poses with the Kalman filter (default) or record the raw predictions")
    p.add_argument("--refine", choices=("map", "none"), default=None,
                   help="map: refine PoseNet by map localisation and tracking (default when the model has a "
                        "map/ beside it); none: PoseNet only")
    p.add_argument("--map", help="map folder (default: map/ beside the model; built by reloc.train or reloc.map)")
    p.add_argument("--out", help="recording to write (default recordings/<source name>.rrd)")
    p.add_argument("--no-recording", action="store_true", help="write no .rrd (e.g. with --spawn)")
    p.add_argument("--spawn", action="store_true", help="also stream to a live Rerun viewer")
    p.add_argument("--trajectory",
                   help="write the poses (filtered if on) in TUM format: t tx ty tz qx qy qz qw")
    p.add_argument("--summary", help="write the summary as JSON (frames, dropped, fps, latency_ms, errors)")
    p.add_argument("--ground-truth", help="TUM trajectory with the true poses of a video (matched by time)")
    p.add_argument("--every", type=positive_int, default=1, help="use every Nth frame")
    p.add_argument("--max-frames", type=positive_int, help="stop after this many frames")
    p.add_argument("--fps", type=positive_float, help="frame rate of an image sequence (default 30)")
    p.add_argument("--bf16", action="store_true", help="bfloat16 autocast for the model (faster on AMX CPUs)")
    p.add_argument("--threads", type=non_negative_int, default=0,
                   help="model threads (default: all cores but one; the other decodes and records)")
    p.add_argument("--backend", choices=BACKENDS, default="auto", help=BACKEND_HELP)
    p.add_argument("--jpeg-quality", type=int_range(1, 100), default=75,
                   help="quality of the images in the recording")
    p.add_argument("--record-size", type=non_negative_int, default=RECORD_SIZE,
                   help="long side in pixels of the images in the recording, which are shrunk to it before JPEG "
                        f"encoding (default {RECORD_SIZE}; 0: as decoded)")
    p.add_argument("--position-noise", type=positive_float,
                   help="filter: measurement std of positions, scene units "
                   "(default 5%% of the scene extent)")
    p.add_argument("--rotation-noise", type=positive_float,
                   help="filter: measurement std of orientations, degrees "
                   f"(default {FilterConfig.rotation_measurement_std_deg:g})")
    p.add_argument("--acceleration-noise", type=positive_float,
                   help="filter: std of the camera's acceleration, scene "
                   "units/s² (default: the training walk's median speed per second)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def filter_overrides(args: argparse.Namespace) -> dict:
    names = {"position_noise": "position_measurement_std", "rotation_noise": "rotation_measurement_std_deg",
             "acceleration_noise": "position_acceleration_std"}
    return {field: getattr(args, arg) for arg, field in names.items() if getattr(args, arg) is not None}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.source is None and args.camera is None:
        if args.model:
            print("error: --model needs a SOURCE (or --camera N)", file=sys.stderr)
            return 2
        from reloc.demo import run_demo

        return run_demo()
    if not args.model:
        print("error: --model is required with a SOURCE (python -m reloc.run alone runs the demo)", file=sys.stderr)
        return 2
    try:
        ckpt = load_checkpoint(args.model)
        the_map = load_map(args.model, args.map, args.refine)
        source = open_source(args.source, args.camera, args.every, args.max_frames, args.fps)
        if args.ground_truth:
            source = WithGroundTruth(source, *read_tum(args.ground_truth))
    except (CheckpointError, SourceError, MapError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = None if args.no_recording else Path(args.out) if args.out else default_output(args.source, args.camera)
    opts = RunOptions(args.filter, out, args.spawn, Path(args.trajectory) if args.trajectory else None,
                      Path(args.summary) if args.summary else None, args.every, args.bf16, args.jpeg_quality,
                      args.quiet, filter_overrides(args), args.threads, args.backend, args.record_size,
                      the_map)
    return report(ckpt, source, opts, args.model)


def load_map(model: str, folder: str | None, refine: str | None) -> Map | None:
    """The model's map when refinement is on: asked for (--refine map or --map), or found beside the model."""
    if refine == "none":
        return None
    path = Path(folder) if folder else map_folder_for(model)
    if refine is None and folder is None and not path.exists():
        return None  # a model without a map: PoseNet only
    return Map.load(path, model)


def report(ckpt: Checkpoint, source: Source, opts: RunOptions, model_name: str) -> int:
    """Run, print the summary and where the outputs are; a failure mid-stream is one line on stderr."""
    try:
        summary, code = run(ckpt, source, opts, model_name)
    except Exception as e:  # noqa: BLE001  (mid-stream failure: the recording is closed, report one line)
        kept = f"; the recording up to this point is in {opts.out}" if opts.out and opts.out.exists() else ""
        print(f"error: {type(e).__name__}: {e}{kept}", file=sys.stderr)
        return 1
    print(format_summary(summary))
    for what, path in (("trajectory", summary["trajectory"]), ("summary", opts.summary)):
        if path:
            print(f"wrote {what} {path}")
    if opts.out is not None:
        print(f"wrote {opts.out}; open it with: rerun {opts.out}")
    return code


if __name__ == "__main__":
    # Ctrl-C during start-up (model loading, opening the source) ends quietly too; during the stream it is
    # handled by the loop, which closes the recording. Unexpected errors: one line, traceback in a log.
    sys.exit(run_main(main))
