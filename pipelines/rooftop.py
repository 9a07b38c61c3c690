"""Train with the default settings on ../shared/data/rooftop, evaluate (nearest neighbour, centre
crop, dense crops) on the test split, and print the README table (paper Table 1 style).

    python pipelines/rooftop.py [--data ../shared/data/rooftop] [--out runs/rooftop] [--skip-train]

Writes OUT/eval_center.json, OUT/eval_dense.json, OUT/cdf.png and OUT/table.md.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from reloc import evaluate, train
from reloc.checkpoint import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]


def table(center: dict, dense: dict, train_minutes: float | None) -> str:
    nn = center["baseline_nn"]
    u = center["units"]
    rows = [
        ("Nearest neighbour (2048-d feature)", nn, None),
        ("PoseNet, centre crop", center, center["ms_per_frame"]),
        (f"PoseNet, dense ({dense['n_crops']} crops)", dense, dense["ms_per_frame"]),
    ]
    lines = [f"| method | position median ({u}) | rotation median (°) | within 0.5 {u}, 5° | ms/frame (2-core CPU) |",
             "|---|---|---|---|---|"]
    for name, r, ms in rows:
        lines.append(f"| {name} | {r['position_median']:.2f} | {r['rotation_median']:.1f} | "
                     f"{100 * r['within_0.5u_5deg']:.0f} % | {'' if ms is None else f'{ms:.1f}'} |")
    if train_minutes is not None:
        lines.append(f"\nTraining: {train_minutes:.1f} min wall time on this machine.")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "rooftop"))
    p.add_argument("--out", default=str(ROOT / "runs" / "rooftop"))
    p.add_argument("--skip-train", action="store_true", help="evaluate an existing OUT/model.pt")
    p.add_argument("--n-crops", type=int, default=128)
    args = p.parse_args()
    out = Path(args.out)
    model = out / "model.pt"
    if not args.skip_train:
        t0 = time.perf_counter()
        train.train(args.data, out, train.TrainConfig())
        print(f"trained in {(time.perf_counter() - t0) / 60:.1f} min")
    minutes = load_checkpoint(model).meta.get("train_seconds", 0) / 60
    center = evaluate.evaluate(model, args.data, "test", "center", baseline="nn")
    dense = evaluate.evaluate(model, args.data, "test", "dense", n_crops=args.n_crops)
    (out / "eval_center.json").write_text(json.dumps(center, indent=1))
    (out / "eval_dense.json").write_text(json.dumps(dense, indent=1))
    print(evaluate.format_table(center))
    print(evaluate.format_table(dense))
    curves = {
        "nearest neighbour": (center["baseline_nn"]["position_errors"], center["baseline_nn"]["rotation_errors"]),
        "PoseNet (centre)": ([f["position_error"] for f in center["frames"]],
                             [f["rotation_error"] for f in center["frames"]]),
        "PoseNet (dense)": ([f["position_error"] for f in dense["frames"]],
                            [f["rotation_error"] for f in dense["frames"]]),
    }
    evaluate.plot_cumulative(curves, out / "cdf.png", center["units"])
    md = table(center, dense, minutes)
    (out / "table.md").write_text(md + "\n")
    print(md)


if __name__ == "__main__":
    main()
