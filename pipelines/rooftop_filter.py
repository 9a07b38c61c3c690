"""Does the Kalman filter earn its place? Stream the rooftop test split (7 stretches of ten consecutive
frames: 31-40, 71-80, ...; each gap restarts the filter) through reloc.run's pipeline and compare the raw
PoseNet poses with the filtered ones.

    python pipelines/rooftop_filter.py [--model runs/rooftop/model.pt] [--data ../shared/data/rooftop]
                                       [--json out.json] [--bf16]

Prints, raw vs filtered: median position error, median rotation error, and jitter (median over consecutive
frame pairs of ||predicted step - true step||). The filter is reloc.run's, with its defaults: noise from the
scene extent, the training walk's motion and each frame's feature distance to the training images, all read
from the checkpoint; frame rate 30 fps. Nothing is fitted to the test frames.
Without --model it uses runs/rooftop/model.pt, or else the newest runs/*/model.pt.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from common import ROOT, default_model  # also puts the project root on sys.path

from reloc.checkpoint import load_checkpoint
from reloc.predict import Predictor
from reloc.run import make_confidence, make_filter
from reloc.stream.loop import StreamLoop
from reloc.stream.sources import open_source
from reloc.stream.summary import accuracy, segments


def evaluate_filter(model: Path, data: Path, bf16: bool = False, overrides: dict | None = None) -> dict:
    ckpt = load_checkpoint(model)
    source = open_source(f"{data}:test")
    loop = StreamLoop(Predictor.from_checkpoint(ckpt, bf16), make_filter(ckpt, source, 1, overrides),
                      recorder=None, progress=False, confidence=make_confidence(ckpt))
    result = loop.run(source)
    out = accuracy(result.records)
    out.update(model=str(model), frames=len(result.records), stretches=len(segments(result.records)),
               units=ckpt.meta.get("units", "units"),
               filter=vars(make_filter(ckpt, source, 1, overrides).config))
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path)
    p.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "rooftop")
    p.add_argument("--json", type=Path, help="also write the numbers here")
    p.add_argument("--bf16", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(2)
    r = evaluate_filter(args.model or default_model(), args.data, args.bf16)
    u = r["units"]
    print(f"{r['model']}: {r['frames']} test frames in {r['stretches']} stretches")
    print(f"{'':10s} {'position median':>16s} {'rotation median':>16s} {'jitter (median)':>16s}")
    for kind in ("raw", "filtered"):
        print(f"{kind:10s} {r[f'position_median_{kind}']:>13.3f} {u[0]:2s} {r[f'rotation_median_{kind}']:>15.2f}° "
              f"{r[f'position_jitter_{kind}']:>13.3f} {u[0]:2s}")
    better = (r["position_median_filtered"] < r["position_median_raw"]
              and r["position_jitter_filtered"] < r["position_jitter_raw"])
    print("filter earns its place: " + ("yes" if better else "NO") + " (lower median position error and jitter)")
    if args.json:
        args.json.write_text(json.dumps(r, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
