"""Does the Kalman filter earn its place, for PoseNet alone and for the refined poses? Stream the rooftop
test split (7 stretches of ten consecutive frames: 31-40, 71-80, ...; each gap restarts the filter and the
tracker) through reloc.run with the model's map, and compare four poses per frame: PoseNet raw, PoseNet
through its own filter, refined (map localisation / tracking, PoseNet where both fail), and fused (the
filter over the refined poses: reloc.run's output).

    python pipelines/rooftop_filter.py [--model runs/rooftop/model.pt] [--data ../shared/data/rooftop]
                                       [--json out.json]

Prints median position and rotation errors and the jitter (median over consecutive frame pairs of
||predicted step - true step||). Everything is reloc.run's defaults: noise from the scene extent, the
training walk's motion, PoseNet's own confidence and each PnP solution's covariance; nothing is fitted to
the test frames. Without --model it uses runs/rooftop/model.pt, or else the newest runs/*/model.pt.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from common import ROOT, default_model  # also puts the project root on sys.path

from reloc.posenet.checkpoint import load_checkpoint
from reloc.stream.relocalize import RunOptions, load_map, run
from reloc.stream.sources import open_source

ROWS = (("raw", "PoseNet raw"), ("posenet_filtered", "PoseNet filtered"), ("refined", "refined"),
        ("filtered", "fused (output)"))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path)
    p.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "rooftop")
    p.add_argument("--json", type=Path, help="also write the summary here")
    args = p.parse_args()
    model = args.model or default_model()
    options = RunOptions(map=load_map(str(model), None, "map"))
    summary, _ = run(load_checkpoint(model), open_source(f"{args.data}:test"), options, str(model))
    u = summary["units"]
    print(f"{model}: {summary['frames']} test frames, {summary['fps']:.1f} frames/s")
    print(f"{'':16s} {'position median':>16s} {'rotation median':>16s} {'jitter (median)':>16s}")
    for kind, label in ROWS:
        print(f"{label:16s} {summary[f'position_median_{kind}']:>13.3f} {u[0]:2s} "
              f"{summary[f'rotation_median_{kind}']:>15.2f}° {summary[f'position_jitter_{kind}']:>13.3f} {u[0]:2s}")
    for name, raw, filtered in (("PoseNet alone", "raw", "posenet_filtered"), ("refined", "refined", "filtered")):
        better = all(summary[f"{q}_{filtered}"] < summary[f"{q}_{raw}"] for q in ("position_median", "position_jitter"))
        print(f"filter earns its place ({name}): " + ("yes" if better else "NO")
              + " (lower median position error and jitter)")
    print("pose sources: " + ", ".join(f"{k} {v:.0%}" for k, v in summary["source_share"].items()))
    if args.json:
        args.json.write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    from reloc.log import configure

    configure(quiet=True)  # the measurements only, no progress bars
    sys.exit(main())
