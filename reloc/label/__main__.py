"""``python -m reloc.label VIDEO --out datasets/NAME``: the command line of ``reloc.label.pipeline``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from reloc import cli
from reloc.label import pipeline
from reloc.label.pipeline import LabelConfig, LabelError, format_report, label
from reloc.label.sfm import SfmOptions


def build_parser() -> argparse.ArgumentParser:
    d, s = LabelConfig(), SfmOptions()
    p = argparse.ArgumentParser(
        prog="python -m reloc.label", formatter_class=argparse.RawDescriptionHelpFormatter,
        description=pipeline.__doc__,
        epilog="Default --fps 2: the PoseNet paper's rate; at walking speed frames are then ~0.7 m apart, "
               "enough parallax for triangulation, while SfM time stays proportional to a few frames per "
               "second of video (30 Hz neighbours are near duplicates that add time, not information).")
    p.add_argument("source", help="video file, or a folder of images (all used, in name order)")
    p.add_argument("--out", required=True, help="dataset folder to create")
    p.add_argument("--fps", type=cli.positive_float, default=d.fps,
                   help="frames per second kept from a video: the "
                   "sharpest (variance of Laplacian) of each 1/fps window")
    p.add_argument("--test-video", help="second video (or folder) of the same place, registered into the "
                   "same model: its frames become the test split")
    p.add_argument("--max-size", type=cli.positive_int, default=d.max_size,
                   help="longest image side written and used")
    p.add_argument("--camera-model", default=s.camera_model, help="COLMAP camera model, shared per video")
    p.add_argument("--camera-params", default="", help="known intrinsics in the model's order at the "
                   "written image size, e.g. SIMPLE_RADIAL 'f,cx,cy,k'; kept fixed (default: estimated)")
    p.add_argument("--overlap", type=cli.non_negative_int, default=s.overlap,
                   help="video neighbours matched per frame")
    p.add_argument("--no-quadratic", action="store_true", help="do not also match frames 2^k apart")
    p.add_argument("--loop-candidates", type=cli.non_negative_int, default=s.loop_candidates,
                   help="far-away frames matched per loop-closure query (0 = no loop closure)")
    p.add_argument("--scale", type=cli.positive_float, default=d.scale,
                   help="multiply all positions by this factor")
    p.add_argument("--known-distance", nargs=3, metavar=("FRAME_A", "FRAME_B", "DISTANCE"),
                   help="metric scale from the distance between two frames' camera centres (a video's "
                        "frames as written to OUT/images, e.g. frame_000010.jpg; photos by their file "
                        "names); units default to m")
    p.add_argument("--units", help="name of the position units "
                   "(default: 'units', or 'm' with --known-distance)")
    p.add_argument("--no-up", dest="align_up", action="store_false",
                   help="keep the SfM orientation instead of turning the estimated up to +z")
    p.add_argument("--speed-factor", type=cli.non_negative_float, default=d.speed_factor,
                   help="video: drop frames whose camera would move or turn more than this many times the "
                        "median step of the video (frames registered from far-away points or from a "
                        "look-alike place), then grow them back from their neighbours; 0 = off")
    p.add_argument("--densify-rounds", type=cli.non_negative_int, default=d.densify_rounds,
                   help="video: where steps are implausible or frames unregistered, take the sharpest frame "
                        "from the middle of each gap between keyframes there and map again, up to this "
                        "many times (0 = off)")
    p.add_argument("--allow-inconsistent", action="store_true",
                   help="write the dataset even when steps a hand-held camera cannot make are left "
                        "(default: refuse and name them); label.json lists them")
    p.add_argument("--min-registered", type=cli.unit_interval, default=d.min_registered,
                   help="fail when the largest model has fewer than this fraction of the frames")
    p.add_argument("--workers", type=cli.non_negative_int, default=s.workers,
                   help="processes for features and matching (0: one per core); any number gives the same "
                        "dataset")
    p.add_argument("--threads", type=cli.non_negative_int, default=s.threads,
                   help="COLMAP threads per process: more than 1 is not bit-repeatable on a loaded CPU")
    p.add_argument("--seed", type=int, default=s.seed)
    p.add_argument("--rrd", help="also save a Rerun recording of the reconstruction here")
    p.add_argument("--no-database", dest="keep_database", action="store_false",
                   help="do not keep OUT/database.db (features and matches)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    cli.add_quiet(p)
    p.add_argument("--verbose", action="store_true", help="show COLMAP's log")
    return p


def config_from_args(args) -> LabelConfig:
    o = SfmOptions(threads=args.threads, workers=args.workers, max_image_size=args.max_size,
                   camera_model=args.camera_model, camera_params=args.camera_params, overlap=args.overlap,
                   quadratic_overlap=not args.no_quadratic, loop_candidates=args.loop_candidates,
                   seed=args.seed)
    known = None
    if args.known_distance:
        a, b, dist = args.known_distance
        try:
            known = (a, b, float(dist))
        except ValueError:
            raise LabelError(f"--known-distance: {dist!r} is not a number") from None
    return LabelConfig(fps=args.fps, max_size=args.max_size, min_registered=args.min_registered,
                       align_up=args.align_up, speed_factor=args.speed_factor,
                       densify_rounds=args.densify_rounds,
                       allow_inconsistent=args.allow_inconsistent, scale=args.scale, known_distance=known,
                       units=args.units, keep_database=args.keep_database, overwrite=args.overwrite,
                       verbose=args.verbose, rrd=args.rrd, sfm=o)


def main(argv: list[str] | None = None) -> int:
    args = cli.parse(build_parser(), argv)
    cfg = config_from_args(args)
    try:
        report = label(args.source, args.out, cfg, args.test_video)
    except KeyboardInterrupt:
        print("error: interrupted; nothing was written", file=sys.stderr)
        return 130
    print(format_report(report, Path(args.out)))
    return 0


if __name__ == "__main__":
    cli.end_on_sigterm()  # as Ctrl-C: its SfM processes end, the temporary output is removed
    sys.exit(cli.run_main(main))
