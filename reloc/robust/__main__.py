"""Robustness runs: corrupted clips, and PoseNet vs the SIFT peer and PoseNet + map on every corruption and level.

    python -m reloc.robust make DATASET[:test] --out clips/ [--corruptions blur,night,...] [--levels 1-5]
    python -m reloc.robust eval MODEL DATASET[:test] --peer sift [--json out.json] [--peer-every 2]
    python -m reloc.robust grid DATASET[:test] --out grid.png

Corruptions (aliases in brackets): motion_blur [blur], defocus_blur [defocus], dusk, night, fog [haze],
rain, jpeg, zoom [intrinsics, lens]; 'all' names every one. Levels are severities 1-5.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from reloc.cli import add_quiet, non_negative_int, parse, positive_float, positive_int, run_main
from reloc.errors import ConfigError
from reloc.outputs import write_text_atomic
from reloc.robust.corruptions import parse_levels, resolve_corruptions


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--corruptions",
        default="all",
        help="comma list of corruptions, 'all' (default) or 'none' (eval: clean images only)",
    )
    p.add_argument("--levels", default="1-5", help="severities, e.g. '1-5' (default) or '1,3,5'")
    p.add_argument("--seed", type=int, default=0, help="seed of the corruptions (default 0)")
    add_quiet(p)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m reloc.robust",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True)

    make = sub.add_parser(
        "make",
        help="write corrupted clips (mp4 + image folders with ground truth)",
        description="Write OUT/<corruption>_<level>.mp4 and OUT/<corruption>_<level>/ (PNG frames "
        "+ transforms.json with the poses and the corrupted images' intrinsics; open it as "
        "OUT/<corruption>_<level>:test), OUT/grid.png and OUT/clips.json.",
    )
    make.add_argument("dataset", help="DATASET or DATASET:split (default split: test)")
    make.add_argument("--out", required=True, help="output folder")
    _add_common(make)
    make.add_argument("--fps", type=positive_float, default=10.0,
                      help="frame rate of the videos (default 10)")
    make.add_argument("--clean", action="store_true", help="also write the uncorrupted clip as OUT/clean")
    make.add_argument("--no-video", action="store_true", help="image folders only")
    make.add_argument("--no-images", action="store_true", help="videos only")

    from reloc.posenet.device import (  # here: the make and grid commands need no torch
        DEVICE_HELP,
        device_name,
    )
    from reloc.posenet.predict import BACKEND_HELP, BACKENDS

    ev = sub.add_parser(
        "eval",
        help="the robustness table: PoseNet (+ Kalman), the SIFT peer and PoseNet + map",
        description="Print and save the robustness table (markdown, JSON with stable keys, "
        "plot of median error vs severity). The peer and PoseNet + map use the model's map (map/ beside "
        "the model, as reloc.train writes it; built from the dataset's train split if missing).",
    )
    ev.add_argument("model", help="checkpoint written by reloc.train (model.pt)")
    ev.add_argument("dataset", help="DATASET or DATASET:split (default split: test)")
    ev.add_argument(
        "--peer", choices=("sift", "none"), default="sift",
        help="sift: also the map rows (the SIFT peer and PoseNet + map); none: PoseNet only (default sift)"
    )
    ev.add_argument(
        "--peer-every",
        type=positive_int,
        default=1,
        help="run the map rows on every Nth test frame only (the slow ones; default 1)",
    )
    ev.add_argument("--map", help="the model's map folder (default: map/ beside MODEL, built there if missing)")
    ev.add_argument("--no-kalman", action="store_true", help="skip the PoseNet + Kalman filter rows")
    ev.add_argument(
        "--fps", type=positive_float, default=10.0, help="frame rate the Kalman filter assumes (default 10)"
    )
    ev.add_argument("--bf16", action="store_true", help="bfloat16 autocast for PoseNet")
    ev.add_argument("--backend", choices=BACKENDS, default="auto", help=BACKEND_HELP)
    ev.add_argument("--device", type=device_name, default="auto", help=DEVICE_HELP)
    ev.add_argument("--threads", type=non_negative_int, default=2, help="model threads (default 2)")
    ev.add_argument(
        "--out",
        help="folder for robust.md, robust.json and robust_severity.png (default: MODEL's folder/robust)",
    )
    ev.add_argument("--json", help="also write the JSON here")
    _add_common(ev)

    grid = sub.add_parser("grid", help="one PNG of every corruption at every level on one frame")
    grid.add_argument("dataset", help="DATASET or DATASET:split (default split: test)")
    grid.add_argument("--out", required=True, help="PNG to write")
    grid.add_argument("--frame", type=non_negative_int,
                      help="index of the frame in the split (default: the middle one)")
    _add_common(grid)
    return p


def cmd_make(args) -> int:
    from reloc.datasets import open_dataset, parse_dataset_spec
    from reloc.robust.make import make_clips

    path, split = parse_dataset_spec(args.dataset)
    dataset = open_dataset(path, split)
    names = resolve_corruptions(args.corruptions)
    if not names and not args.clean:
        raise ConfigError("no clip to make: name some corruptions or add --clean")
    clips = make_clips(
        dataset,
        args.out,
        names,
        parse_levels(args.levels),
        args.seed,
        args.fps,
        video=not args.no_video,
        images=not args.no_images,
        clean=args.clean,
    )
    for c in clips:
        print(f"{c['name']}: " + ", ".join(c[k] for k in ("video", "images") if k in c))
    print(f"wrote {len(clips)} clips, {Path(args.out) / 'grid.png'} and {Path(args.out) / 'clips.json'}")
    return 0


def cmd_eval(args) -> int:
    import torch

    from reloc.datasets import parse_dataset_spec
    from reloc.robust.evaluate import RobustConfig, run_robustness, to_json
    from reloc.robust.report import markdown, plot_severity

    torch.set_num_threads(args.threads)
    config = RobustConfig(
        resolve_corruptions(args.corruptions),
        parse_levels(args.levels),
        args.seed,
        None if args.peer == "none" else args.peer,
        args.peer_every,
        not args.no_kalman,
        args.fps,
        args.bf16,
        args.backend,
        args.device,
    )
    path, split = parse_dataset_spec(args.dataset)
    if not Path(args.model).is_file():
        raise FileNotFoundError(f"checkpoint not found: {args.model}")
    result = run_robustness(args.model, path, split, config, args.map)
    out = Path(args.out) if args.out else Path(args.model).parent / "robust"
    out.mkdir(parents=True, exist_ok=True)
    text = markdown(result)
    print(text)
    write_text_atomic(out / "robust.md", text + "\n")
    write_text_atomic(out / "robust.json", to_json(result))
    written = [out / "robust.md", out / "robust.json"]
    if config.corruptions:
        written.append(plot_severity(result, out / "robust_severity.png"))
    if args.json:
        write_text_atomic(args.json, to_json(result))
        written.append(Path(args.json))
    print("wrote " + ", ".join(map(str, written)))
    return 0


def cmd_grid(args) -> int:
    from reloc.datasets import open_dataset, parse_dataset_spec
    from reloc.posenet.preprocess import load_rgb
    from reloc.robust.grid import save_grid

    path, split = parse_dataset_spec(args.dataset)
    frames = open_dataset(path, split).frames
    index = len(frames) // 2 if args.frame is None else args.frame
    if not 0 <= index < len(frames):
        raise ConfigError(f"--frame {index} is outside the split's {len(frames)} frames")
    image = load_rgb(frames[index].image_path)
    print(f"wrote {save_grid(image, args.out, resolve_corruptions(args.corruptions), args.seed)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse(build_parser(), argv)
    try:
        return {"make": cmd_make, "eval": cmd_eval, "grid": cmd_grid}[args.command](args)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(run_main(main))
