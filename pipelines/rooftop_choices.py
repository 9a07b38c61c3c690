"""Re-check the refined stream's design choices on the validation split (never on test): each choice is
streamed on rooftop's ``val`` split with the default and with it changed, everything else at reloc.run's
defaults, and the fused output's median errors are compared.

    python pipelines/rooftop_choices.py [--model runs/rooftop/model.pt] [--data ../shared/data/rooftop]
                                        [--split val] [--json out.json]

The choices: the focal-length check's gain (``lens_gain``; inf never replaces the map's lens), the
disagreement gate (``gate_fraction``) and how often a tracked stream is checked against the map
(``keyframe_every``). The tables are docs/experiments.md's; the model is trained with the validation
blocks held out (pipelines/rooftop.py), so these frames were never learned from.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace
from pathlib import Path

from common import ROOT, default_model  # also puts the project root on sys.path

from reloc.posenet.checkpoint import load_checkpoint
from reloc.stream.refine import RefineConfig
from reloc.stream.relocalize import RunOptions, load_map, run
from reloc.stream.sources import open_source

DEFAULT = RefineConfig()
VARIANTS = {
    "default": {},
    "lens gain 1.1": {"refine_config": replace(DEFAULT, lens_gain=1.1)},
    "lens gain 1.5": {"refine_config": replace(DEFAULT, lens_gain=1.5)},
    "no focal-length check": {"refine_config": replace(DEFAULT, lens_gain=math.inf)},
    "gate 10 %": {"refine_config": replace(DEFAULT, gate_fraction=0.10)},
    "gate 50 %": {"refine_config": replace(DEFAULT, gate_fraction=0.50)},
    "keyframe every 5": {"refine_config": replace(DEFAULT, keyframe_every=5)},
}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path)
    p.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "rooftop")
    p.add_argument("--split", default="val")
    p.add_argument("--json", type=Path, help="also write every variant's summary here")
    p.add_argument("--only", nargs="+", choices=VARIANTS, metavar="VARIANT", help="run only these variants")
    args = p.parse_args()
    model = args.model or default_model()
    ckpt, the_map = load_checkpoint(model), load_map(str(model), None, "map")
    summaries = {}
    print(f"{model} on {args.data.name}:{args.split}")
    print("| variant | fused position median | fused rotation median | map / tracked / PoseNet | frames/s |\n"
          "|---|---|---|---|---|")
    for name, change in VARIANTS.items():
        if args.only and name not in args.only:
            continue
        options = RunOptions(map=the_map, **change)
        summary, _ = run(ckpt, open_source(f"{args.data}:{args.split}"), options, str(model))
        summaries[name] = summary
        shares = " / ".join(f"{100 * summary['source_share'][k]:.0f}" for k in ("map", "tracked", "posenet"))
        print(f"| {name} | {summary['position_median_filtered']:.3f} {summary['units']} | "
              f"{summary['rotation_median_filtered']:.2f}° | {shares} % | {summary['fps']:.1f} |", flush=True)
    if args.json:
        args.json.write_text(json.dumps(summaries, indent=1))
    return 0


if __name__ == "__main__":
    from reloc.log import configure

    configure(quiet=True)  # the measurements only, no progress bars
    sys.exit(main())
