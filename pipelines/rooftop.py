"""Train with the default settings on ../shared/data/rooftop, evaluate (nearest neighbour, centre
crop, dense crops) on the validation and the test split, and print the README table (paper Table 1
style). With several ``--seeds`` each seed trains its own model and the table gives the spread.

    python pipelines/rooftop.py [--data ../shared/data/rooftop] [--out runs/rooftop] [--seeds 0 1 2]
                                [--skip-train]

The first seed's model is OUT/model.pt, the others OUT/seed-K/model.pt. Writes eval_center.json,
eval_dense.json, eval_val.json and cdf.png beside each model, and OUT/table.md.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from reloc.posenet import evaluate
from reloc.posenet import trainer as train
from reloc.posenet.checkpoint import load_checkpoint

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


def spread(rows: list[dict], key: str) -> str:
    values = [r[key] for r in rows]
    return f"{np.median(values):.2f} ({min(values):.2f}–{max(values):.2f})"


def seed_table(runs: list[tuple[int, dict, dict]]) -> str:
    """One row per seed (validation, then test), and the median and range over the seeds."""
    u = runs[0][1]["units"]
    lines = [f"| seed | val position ({u}) | val rotation (°) | test NN | test centre crop | minutes |",
             "|---|---|---|---|---|---|"]
    for seed, val, center in runs:
        nn = center["baseline_nn"]
        lines.append(f"| {seed} | {val['position_median']:.2f} | {val['rotation_median']:.1f} | "
                     f"{nn['position_median']:.2f} {u} / {nn['rotation_median']:.1f}° | "
                     f"{center['position_median']:.2f} {u} / {center['rotation_median']:.1f}° | "
                     f"{center['train_minutes']:.1f} |")
    vals, centers = [r[1] for r in runs], [r[2] for r in runs]
    lines.append(f"| median (range) | {spread(vals, 'position_median')} | {spread(vals, 'rotation_median')} | "
                 f"{spread([c['baseline_nn'] for c in centers], 'position_median')} {u} / "
                 f"{spread([c['baseline_nn'] for c in centers], 'rotation_median')}° | "
                 f"{spread(centers, 'position_median')} {u} / {spread(centers, 'rotation_median')}° | |")
    return "\n".join(lines)


def train_and_evaluate(data: str, out: Path, seed: int, skip_train: bool, n_crops: int) -> tuple[dict, dict, dict]:
    model = out / "model.pt"
    if not skip_train:
        t0 = time.perf_counter()
        train.train(data, out, train.TrainConfig(seed=seed))
        print(f"seed {seed}: trained in {(time.perf_counter() - t0) / 60:.1f} min")
    val = evaluate.evaluate(model, data, "val", "center")
    center = evaluate.evaluate(model, data, "test", "center", baseline="nn")
    center["train_minutes"] = load_checkpoint(model).meta.get("train_seconds", 0) / 60
    dense = evaluate.evaluate(model, data, "test", "dense", n_crops=n_crops)
    for name, result in (("eval_val", val), ("eval_center", center), ("eval_dense", dense)):
        (out / f"{name}.json").write_text(json.dumps(result, indent=1))
    curves = {
        "nearest neighbour": (center["baseline_nn"]["position_errors"], center["baseline_nn"]["rotation_errors"]),
        "PoseNet (centre)": ([f["position_error"] for f in center["frames"]],
                             [f["rotation_error"] for f in center["frames"]]),
        "PoseNet (dense)": ([f["position_error"] for f in dense["frames"]],
                            [f["rotation_error"] for f in dense["frames"]]),
    }
    evaluate.plot_cumulative(curves, out / "cdf.png", center["units"])
    return val, center, dense


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "rooftop"))
    p.add_argument("--out", default=str(ROOT / "runs" / "rooftop"))
    p.add_argument("--skip-train", action="store_true", help="evaluate an existing OUT/model.pt")
    p.add_argument("--n-crops", type=int, default=128)
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="one model per seed; the table gives the spread")
    args = p.parse_args()
    out = Path(args.out)
    runs = []
    for k, seed in enumerate(args.seeds):
        folder = out if k == 0 else out / f"seed-{seed}"
        val, center, dense = train_and_evaluate(args.data, folder, seed, args.skip_train, args.n_crops)
        print(evaluate.format_table(center))
        print(evaluate.format_table(dense))
        if k == 0:
            first = (center, dense)
        runs.append((seed, val, center))
    md = table(*first, first[0]["train_minutes"]) + "\n\n" + seed_table(runs)
    (out / "table.md").write_text(md + "\n")
    print(md)


if __name__ == "__main__":
    from reloc.log import configure

    configure()  # progress bars and messages on stderr
    main()
