"""Export a checkpoint to one ONNX graph (backbone + heads) for ONNX Runtime or any other ONNX engine:

    python -m reloc.export runs/NAME/model.pt [--out runs/NAME/model.onnx]

Input ``images`` (N, 3, crop, crop), normalised as the checkpoint's preprocessing says (stored in the graph's
metadata, key ``preprocess``); the batch dimension is dynamic (dense crops run as one batch). Outputs
``position`` (N, 3, scene units), ``quaternion`` (N, 4, unit, w x y z), ``feature`` (N, 2048) and, with an
anchor head, ``anchor_logits`` (N, A). The metadata also holds the checkpoint's sha256, so a cached graph
(``cached_onnx``) is rebuilt when its checkpoint changes.
"""

from __future__ import annotations

import argparse
import sys

from reloc.cli import add_quiet, parse, run_main
from reloc.posenet.export import export_checkpoint


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m reloc.export", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", help="checkpoint written by reloc.train (model.pt)")
    p.add_argument("--out", help="ONNX file to write (default: MODEL with the suffix .onnx)")
    add_quiet(p)
    args = parse(p, argv)
    out = export_checkpoint(args.model, args.out)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
