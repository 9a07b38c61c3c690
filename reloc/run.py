"""Relocalize every frame of a video, image folder, dataset split or camera and record it for Rerun.

    python -m reloc.run SOURCE --model runs/NAME/model.pt [--filter kalman|none] [--save recordings/NAME.rrd]
                        [--spawn | --connect [--url URL] | --serve] [--trajectory out.txt] [--summary out.json]
    python -m reloc.run [OPTIONS]       the demo: a synthetic scene, a model trained on it (cached), its test
                                        video streamed to recordings/demo.rrd (with --live, --spawn, ... too)

SOURCE is a video file (mp4, avi, mov, mkv, ...), an image file, folder or glob ("frames/*.png"), a dataset
split (DATASET:test, whose poses are the ground truth), or use --camera N. Open the recording with
``rerun recordings/NAME.rrd``; watch a stream live in a new viewer (--spawn), in a viewer that is already
running (``rerun`` in another terminal, then --connect) or in a browser (--serve).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import rerun as rr

from reloc.cli import add_quiet, int_range, non_negative_int, parse, positive_float, positive_int, run_main
from reloc.errors import ConfigError
from reloc.log import logger
from reloc.posenet.checkpoint import load_checkpoint
from reloc.posenet.device import DEVICE_HELP, device_name
from reloc.posenet.predict import BACKEND_HELP, BACKENDS
from reloc.stream.pose_filter import FilterConfig
from reloc.stream.recording import RECORD_SIZE, VIEWERS
from reloc.stream.relocalize import RunOptions, load_map, run_and_report
from reloc.stream.sources import open_source
from reloc.stream.tum import WithGroundTruth, read_tum

log = logger(__name__)


def default_output(spec: str | None, camera: int | None) -> Path:
    if camera is not None:
        return Path("recordings") / f"camera{camera}.rrd"
    name = Path(spec.rstrip("/").split(":")[0]).stem if spec else "run"
    return Path("recordings") / f"{''.join(c if c.isalnum() or c in '-_' else '_' for c in name) or 'run'}.rrd"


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
    p.add_argument("--live", action=argparse.BooleanOptionalAction, default=None,
                   help="as a live camera needs it (the default with --camera): frames taken at their own "
                        "times (a file plays at its frame rate), the newest only, so a frame that arrives "
                        "while the last is processed is dropped and counted; map localisation in the "
                        "background, never waited for, its answer fused at its own time")
    p.add_argument("--latency-frames", type=non_negative_int, default=0, metavar="N",
                   help="offline: take each map localisation's answer exactly N frames after its frame, "
                        "computed in the background meanwhile (the same poses on every run and machine; "
                        "0, the default: at once)")
    rr.script_add_args(p)  # Rerun's own flags: --save, --connect, --url, --serve, --headless, --stdout
    p.add_argument("--out", dest="save", help="the same as --save: recording to write "
                   "(default recordings/<source name>.rrd)")
    p.add_argument("--no-recording", action="store_true", help="write no .rrd (e.g. with --connect)")
    p.add_argument("--spawn", action="store_true", help="also stream to a new Rerun viewer")
    p.add_argument("--trajectory",
                   help="write the poses (filtered if on) in TUM format: t tx ty tz qx qy qz qw")
    p.add_argument("--summary", help="write the summary as JSON (frames, dropped, fps, latency_ms, errors)")
    p.add_argument("--ground-truth", help="TUM trajectory with the true poses of a video (matched by time)")
    p.add_argument("--every", type=positive_int, default=1, help="use every Nth frame")
    p.add_argument("--max-frames", type=positive_int, help="stop after this many frames")
    p.add_argument("--fps", type=positive_float, help="frame rate of an image sequence (default 30)")
    p.add_argument("--bf16", action="store_true", help="bfloat16 autocast for the model (torch backend; faster only where the CPU computes bfloat16 natively)")
    p.add_argument("--threads", type=non_negative_int, default=0,
                   help="model threads (default: all cores but one; the other decodes and records)")
    p.add_argument("--backend", choices=BACKENDS, default="auto", help=BACKEND_HELP)
    p.add_argument("--device", type=device_name, default="auto", help=DEVICE_HELP)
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
    add_quiet(p)
    return p


def filter_overrides(args: argparse.Namespace) -> dict:
    names = {"position_noise": "position_measurement_std", "rotation_noise": "rotation_measurement_std_deg",
             "acceleration_noise": "position_acceleration_std"}
    return {field: getattr(args, arg) for arg, field in names.items() if getattr(args, arg) is not None}


def main(argv: list[str] | None = None) -> int:
    args = parse(build_parser(), argv)
    # the flags first, before the demo is made (minutes on a first run) or a model loaded: a wrong one is
    # said at once
    viewer = live_viewer(args)
    live = args.camera is not None if args.live is None else args.live
    if live and args.latency_frames:
        raise ConfigError("--latency-frames is the deterministic offline mode: use it without --live")
    demo = args.source is None and args.camera is None
    if demo:
        refused = the_demo_as_source(args)
        if refused:
            print(f"error: {refused}", file=sys.stderr)
            return 2
    if not args.model:
        print("error: --model is required with a SOURCE (python -m reloc.run alone runs the demo)", file=sys.stderr)
        return 2
    ckpt = load_checkpoint(args.model)
    relocalization_map = load_map(args.model, args.map, args.refine)
    source = open_source(args.source, args.camera, args.every, args.max_frames, args.fps)
    if args.ground_truth:
        source = WithGroundTruth(source, *read_tum(args.ground_truth))
    out = None if args.no_recording else Path(args.save) if args.save else default_output(args.source, args.camera)
    opts = RunOptions(filter=args.filter, out=out, viewer=viewer, viewer_url=args.url,
                      trajectory=Path(args.trajectory) if args.trajectory else None,
                      summary=Path(args.summary) if args.summary else None, every=args.every, bf16=args.bf16,
                      jpeg_quality=args.jpeg_quality, filter_overrides=filter_overrides(args),
                      threads=args.threads, backend=args.backend, device=args.device, record_size=args.record_size,
                      map=relocalization_map, live=live, latency_frames=args.latency_frames)
    code = run_and_report(ckpt, source, opts, args.model)
    if demo and code == 0:
        scene = Path(args.source).parent
        log.info(f"(demo inputs cached in {scene.parent}; try also: python -m reloc.run {scene}:test "
                 f"--model {args.model} --filter none)")
    return code


def the_demo_as_source(args: argparse.Namespace) -> str | None:
    """No SOURCE and no camera: the demo's test video, its truth and its model (made once, then cached)
    become the source, ground truth and model, so that every other option applies to the demo too. Returns
    why not when a flag asks for inputs of its own."""
    for flag, given in (("--model", args.model), ("--map", args.map), ("--ground-truth", args.ground_truth)):
        if given:
            return f"{flag} needs a SOURCE (or --camera N); the demo brings its own"
    from reloc.demo import DEMO_RECORDING, prepare

    scene, model = prepare()
    args.source, args.ground_truth, args.model = str(scene / "test.mp4"), str(scene / "test_groundtruth.txt"), str(model)
    args.save = args.save or str(DEMO_RECORDING)
    log.info(f"streaming the demo's test video {args.source} through {model} ...")
    return None


def live_viewer(args: argparse.Namespace) -> str | None:
    """The one live viewer asked for (Rerun's flags plus --spawn); the recording file is separate."""
    if args.stdout:
        raise ConfigError("--stdout is not supported: reloc.run prints its summary there; use --save FILE, "
                          "--connect or --serve")
    asked = [name for name in VIEWERS if getattr(args, name)]
    if len(asked) > 1:
        raise ConfigError(f"choose one live viewer: {' or '.join('--' + name for name in asked)}")
    if args.url and asked != ["connect"]:
        raise ConfigError("--url is the address of a running viewer: use it with --connect")
    return asked[0] if asked else None


if __name__ == "__main__":
    # Ctrl-C during start-up (model loading, opening the source) ends quietly too; during the stream it is
    # handled by the loop, which closes the recording. Unexpected errors: one line, traceback in a log.
    sys.exit(run_main(main))
