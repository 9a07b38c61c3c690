"""Train PoseNet on a dataset folder: ``python -m reloc.train DATASET --out runs/NAME``.

The options are ``reloc.posenet.trainer.TrainConfig``'s fields, with their defaults and help texts from there.
On several GPUs (or CPU processes): ``torchrun --nproc-per-node N -m reloc.train DATASET --out runs/NAME``
(reloc.posenet.distributed).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import fields
from pathlib import Path

from reloc.cli import add_quiet, end_on_sigterm, parse, run_main
from reloc.posenet.distributed import Ranks
from reloc.posenet.trainer import TrainConfig, train


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m reloc.train",
        description="Train a PoseNet camera relocalizer on a dataset folder (nerfstudio transforms.json, "
                    "Cambridge Landmarks, 7-Scenes or a COLMAP model). The defaults are the best general "
                    "settings measured (docs/benchmarks.md).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("dataset", help="dataset folder")
    p.add_argument("--out", required=True, help="output folder; the checkpoint is OUT/model.pt")
    defaults = TrainConfig()
    for f in fields(TrainConfig):
        default = getattr(defaults, f.name)
        kind = {"action": argparse.BooleanOptionalAction} if isinstance(default, bool) else {"type": type(default)}
        kind.update({k: v for k, v in f.metadata.items() if k != "help"})  # a field's own type= checks its range
        p.add_argument("--" + f.name.replace("_", "-"), default=default, help=f.metadata["help"], **kind)
    p.add_argument("--val-split", default="val", help="split shown as validation: 'val' (whole blocks of "
                   "training frames held out, not trained on), another split, or '' for none (then every "
                   "training frame is learned from: a final model); monitoring only, never used to pick a "
                   "checkpoint")
    p.add_argument("--resume", action="store_true", help="continue OUT/model.pt")
    add_quiet(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = vars(parse(build_parser(), argv))
    cfg = TrainConfig(**{f.name: args[f.name] for f in fields(TrainConfig)})
    t0 = time.perf_counter()
    try:
        path = train(args["dataset"], args["out"], cfg, args["val_split"] or None, args["resume"])
    except KeyboardInterrupt:
        print(f"\ninterrupted: the last finished epoch is saved in {Path(args['out']) / 'model.pt'} "
              "(continue with --resume)", file=sys.stderr)
        return 130
    if Ranks.from_environment().is_main:  # under torchrun: once, not once per process
        print(f"saved {path} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    end_on_sigterm()  # a preemption or `kill` keeps the last finished epoch, as Ctrl-C does
    sys.exit(run_main(main))
