"""The refined stream on places it was not tuned on: each development capture (docs/devset.md; real captures
of other places, kept outside the repository for their licences) gets a fixed train/test split, is trained
with `reloc.train` defaults, and its test frames are streamed through `reloc.run` with the map:

    python pipelines/devset.py [--root ../devdata] [--names desk_bottle,beer,fox] [--out runs/devset]
                               [--skip-train]   # reuse the models, build their maps again

The captures stay as they came: each is seen through OUT/NAME/data, a folder of links to its images and
pose files plus the split (train.txt / test.txt). The split, in capture order (names in natural order), puts
every fourth block of five frames in test. Prints (and writes to OUT/table.md) one row per capture: PoseNet
alone, refined and fused medians (also as % of the scene extent), the share of each pose source, the map's
failures by cause, and ms per frame, with the CPU model. `lab_room` is held out: pass it by name, once,
after tuning is frozen.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from statistics import median

from common import ROOT, cpu_model  # also puts the project root on sys.path

from reloc.colmap import load_pycolmap
from reloc.datasets import open_dataset
from reloc.datasets.readers import find_colmap_model
from reloc.label.keyframes import natural_key
from reloc.posenet.checkpoint import load_checkpoint
from reloc.stream.refine import SOURCES

TUNING = ("desk_bottle", "beer", "fox")
POSE_FILES = ("images", "sparse", "transforms.json")
BLOCK, PERIOD = 5, 4  # blocks of five frames; every fourth block is test


def split_view(capture: Path, view: Path) -> Path:
    """A folder of links to ``capture``'s images and poses plus train.txt / test.txt."""
    view.mkdir(parents=True, exist_ok=True)
    for name in POSE_FILES:
        if (capture / name).exists() and not (view / name).exists():
            (view / name).symlink_to((capture / name).resolve())
    names = sorted((f.name for f in open_dataset(view, "all").frames), key=natural_key)
    test = [n for i, n in enumerate(names) if (i // BLOCK) % PERIOD == PERIOD - 1]
    train = [n for n in names if n not in set(test)]
    (view / "train.txt").write_text("\n".join(train) + "\n")
    (view / "test.txt").write_text("\n".join(test) + "\n")
    return view


def labels_points_per_image(view: Path, names: list[str]) -> float | None:
    """The capture's own SfM model (where it has a COLMAP one), as a map of the images ``names`` would hold
    it: per image (median), its points that at least two of those images see. None without one."""
    model = find_colmap_model(view)
    if model is None:
        return None
    rec = load_pycolmap().Reconstruction(str(model))
    train = set(names)
    seen: dict[int, list[int]] = {}
    for image in rec.images.values():
        if image.name in train:
            ids = {p.point3D_id for p in image.points2D if p.has_point3D()}
            seen[image.image_id] = list(ids)
    views = Counter(i for ids in seen.values() for i in ids)
    return float(median(sum(views[i] >= 2 for i in ids) for ids in seen.values()))


def reloc(*args: str) -> None:
    subprocess.run([sys.executable, "-m", *args, "--quiet"], cwd=ROOT, check=True)


def evaluate(name: str, capture: Path, out: Path, skip_train: bool) -> dict:
    view = split_view(capture, out / "data")
    model = out / "model.pt"
    started = time.perf_counter()
    if skip_train and model.is_file():
        reloc("reloc.map", str(view), "--model", str(model))  # the map's settings may have changed
    else:
        reloc("reloc.train", str(view), "--out", str(out))
    train_min = (time.perf_counter() - started) / 60
    summary = out / "summary.json"
    reloc("reloc.run", f"{view}:test", "--model", str(model), "--no-recording", "--summary", str(summary))
    s = json.loads(summary.read_text())
    extent = float(load_checkpoint(model).meta["scene"]["extent"])
    the_map = json.loads((out / "map" / "map.json").read_text())
    points = the_map["points_per_image_median"], labels_points_per_image(view, the_map["names"])
    return {"name": name, "summary": s, "extent": extent, "train_min": train_min, "points": points,
            "frames": (len(open_dataset(view, "train").frames), len(open_dataset(view, "test").frames))}


def row(r: dict) -> str:
    s, extent = r["summary"], r["extent"]

    def err(kind: str) -> str:
        pos, rot = s[f"position_median_{kind}"], s[f"rotation_median_{kind}"]
        return f"{pos:.3f} ({100 * pos / extent:.1f} %) / {rot:.2f}°"

    share = s.get("source_share", {})
    sources = " / ".join(f"{100 * share.get(k, 0):.0f}" for k in SOURCES)
    failures = ", ".join(f"{k} {v}" for k, v in s.get("map_failures", {}).items()) or "none"
    ours, labels = r["points"]
    points = f"{ours:.0f}" + ("" if labels is None else f" ({labels:.0f})")
    return (f"| {r['name']} | {r['frames'][0]} / {r['frames'][1]} | {extent:.2f} | {err('raw')} | "
            f"{err('refined')} | {err('filtered')} | {sources} | {failures} | {points} | {1000 / s['fps']:.0f} |")


def table(results: list[dict]) -> str:
    head = ("| capture | train / test frames | extent (u) | PoseNet | refined | fused | map / projected / tracked / PoseNet % "
            "| map failures | map points per image (the capture's SfM model) | ms/frame |\n"
            "|---|---|---|---|---|---|---|---|---|---|")
    return "\n".join([head, *(row(r) for r in results)])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=ROOT.parent / "devdata", help="folder of the captures")
    ap.add_argument("--names", default=",".join(TUNING), help="comma-separated captures under --root")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "devset")
    ap.add_argument("--skip-train", action="store_true",
                    help="reuse OUT/NAME/model.pt where it exists (its map is built again)")
    args = ap.parse_args()
    results = []
    for name in args.names.split(","):
        capture = args.root / name
        if not capture.is_dir():
            raise SystemExit(f"error: {capture} not found (docs/devset.md says how to fetch the captures)")
        results.append(evaluate(name, capture, args.out / name, args.skip_train))
        print(row(results[-1]), flush=True)
    text = f"{table(results)}\n\nMeasured {time.strftime('%Y-%m-%d')} on {cpu_model()}, {os.cpu_count()} cores."
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
