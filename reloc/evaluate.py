"""Evaluate a checkpoint on a dataset split:
``python -m reloc.evaluate MODEL DATASET [--split test] [--crops center|dense] [--baseline nn] [--json F]``.

Prints median / mean / p90 position and rotation errors, the fraction of frames within thresholds,
frames per second, and (``--baseline nn``) the paper's nearest-neighbour baseline: the pose of the
training image whose 2048-d localization feature is nearest. ``--plot`` saves cumulative histograms.
"""

from __future__ import annotations

import argparse
import json
import sys

from reloc.cli import add_quiet, parse, positive_int, run_main
from reloc.datasets import SPLITS
from reloc.outputs import write_text_atomic
from reloc.posenet.device import DEVICE_HELP, device_name
from reloc.posenet.evaluate import evaluate, format_table, plot_cumulative
from reloc.posenet.predict import BACKEND_HELP, BACKENDS


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m reloc.evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", help="checkpoint written by reloc.train (model.pt)")
    p.add_argument("dataset", help="dataset folder")
    p.add_argument("--split", default="test", choices=SPLITS)
    p.add_argument("--crops", default="center", choices=("center", "dense"))
    p.add_argument("--n-crops", type=positive_int, default=128, help="dense crops per image (paper: 128)")
    p.add_argument("--baseline", choices=("nn",), help="also run the nearest-neighbour baseline")
    p.add_argument("--bf16", action="store_true", help="bfloat16 autocast on the CPU (torch backend)")
    p.add_argument("--backend", choices=BACKENDS, default="auto", help=BACKEND_HELP)
    p.add_argument("--device", type=device_name, default="auto", help=DEVICE_HELP)
    p.add_argument("--json", help="write the numbers (and per-frame errors) to this file")
    p.add_argument("--plot", help="save cumulative error histograms to this PNG")
    add_quiet(p)
    args = parse(p, argv)
    result = evaluate(args.model, args.dataset, args.split, args.crops, args.n_crops, args.baseline, args.bf16,
                      backend=args.backend, device=args.device)
    print(format_table(result))
    if args.json:
        write_text_atomic(args.json, json.dumps(result, indent=1))
        print(f"wrote {args.json}")
    if args.plot:
        curves = {f"PoseNet ({args.crops})": ([f["position_error"] for f in result["frames"]],
                                              [f["rotation_error"] for f in result["frames"]])}
        if "baseline_nn" in result:
            curves["nearest neighbour"] = (result["baseline_nn"]["position_errors"],
                                           result["baseline_nn"]["rotation_errors"])
        print(f"wrote {plot_cumulative(curves, args.plot, result['units'])}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
