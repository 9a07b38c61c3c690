"""(Re)build the map beside a model:

    python -m reloc.map DATASET --model runs/NAME/model.pt [--out runs/NAME/map] [--max-keypoints 1024]

What the map holds and how it is built: ``reloc.stream.map_store``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from reloc.cli import add_quiet, parse, positive_float, positive_int, run_main
from reloc.stream.map_store import MAP_META, MapConfig, build_map_for_model, folder_bytes


def build_parser() -> argparse.ArgumentParser:
    d = MapConfig()
    p = argparse.ArgumentParser(prog="python -m reloc.map", description="(Re)build the map beside a model: local "
                                "features of the training images triangulated at their known poses, for "
                                "map localisation and tracking in reloc.run.")
    p.add_argument("dataset", help="the dataset folder the model was trained on (its train split is mapped)")
    p.add_argument("--model", required=True, help="checkpoint (model.pt) the map belongs to")
    p.add_argument("--out", help="map folder (default: map/ beside the model)")
    p.add_argument("--max-keypoints", type=positive_int, default=d.max_keypoints, help="SIFT keypoints per image")
    p.add_argument("--contrast-threshold", type=positive_float, default=d.contrast_threshold,
                   help="SIFT's contrast threshold (OpenCV's scale, its default 0.04; lower finds more keypoints "
                   "in flat scenes); default: chosen for the scene from its training images")
    add_quiet(p)
    return p


def main(argv: list[str] | None = None) -> int:
    """Errors (a bad dataset, checkpoint or image) become one line in ``run_main``; the map is written
    atomically, so an interrupted build leaves none."""
    args = parse(build_parser(), argv)
    t0 = time.perf_counter()
    config = MapConfig(max_keypoints=args.max_keypoints, contrast_threshold=args.contrast_threshold)
    folder = build_map_for_model(args.dataset, args.model, args.out, config)
    info = json.loads((folder / MAP_META).read_text())
    print(f"wrote {folder}: {info['n_points3D']} points, {info['n_observations']} observations "
          f"({info['points_per_image_median']:.0f} points per image, median; SIFT contrast threshold "
          f"{info['config']['contrast_threshold']}), "
          f"{folder_bytes(folder) / 2**20:.1f} MiB, {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
