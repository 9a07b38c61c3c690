"""The robustness table on ../shared/data/rooftop: every corruption x levels 1-5, PoseNet (centre crop),
PoseNet + Kalman filter, the SIFT + PnP peer (the model's map) and PoseNet + map, plus the corruption grid
and the night clip.

    python pipelines/rooftop_robust.py [--model runs/rooftop/model.pt] [--peer-every 1] [--out runs/rooftop/robust]

Every method sees all 70 test frames of every condition (--peer-every N: the map rows every Nth). The map
is the one reloc.train wrote beside the model (built if missing). Writes OUT/robust.md, OUT/robust.json,
OUT/robust_severity.png, OUT/grid.png and, with --clips, the night_3 clip under OUT/clips/.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from common import ROOT, default_model

from reloc.robust.__main__ import main as robust


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "rooftop"))
    p.add_argument(
        "--model", help="checkpoint (default runs/rooftop/model.pt, else the newest runs/*/model.pt)"
    )
    p.add_argument("--out", help="output folder (default: MODEL's folder/robust)")
    p.add_argument("--peer-every", type=int, default=1, help="the map rows see every Nth test frame (default 1)")
    p.add_argument("--levels", default="1-5")
    p.add_argument("--clips", action="store_true", help="also write the night_3 clip (mp4 + frames)")
    args = p.parse_args()
    model = args.model or str(default_model())
    out = Path(args.out) if args.out else Path(model).parent / "robust"
    t0 = time.perf_counter()
    common = ["--seed", "0"]
    if robust(["grid", f"{args.data}:test", "--out", str(out / "grid.png"), *common]) != 0:
        return 1
    rc = robust(
        [
            "eval",
            model,
            f"{args.data}:test",
            "--peer",
            "sift",
            "--peer-every",
            str(args.peer_every),
            "--levels",
            args.levels,
            "--out",
            str(out),
            *common,
        ]
    )
    if rc == 0 and args.clips:
        rc = robust(
            [
                "make",
                f"{args.data}:test",
                "--out",
                str(out / "clips"),
                "--corruptions",
                "night",
                "--levels",
                "3",
                "--clean",
                *common,
            ]
        )
    print(f"total wall time {(time.perf_counter() - t0) / 60:.1f} min")
    return rc


if __name__ == "__main__":
    from reloc.log import configure

    configure()  # progress bars and messages on stderr
    sys.exit(main())
