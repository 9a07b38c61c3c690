"""The robustness table as markdown, and a plot of median error against severity per corruption."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from reloc.outputs import save_figure

LABELS = {"posenet": "PoseNet", "posenet_kalman": "PoseNet + Kalman", "sift": "SIFT + PnP",
          "posenet_map": "PoseNet + map"}
COLOURS = {"posenet": "tab:blue", "posenet_kalman": "tab:green", "sift": "tab:red", "posenet_map": "tab:orange"}


def _num(x: float | None, digits: int) -> str:
    return "∞" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def _mib(n: int) -> str:
    return f"{n / 2**20:.1f} MiB"


def _load(result: dict) -> str:
    load = result.get("load_average")
    if not load:
        return ""
    # this run alone keeps the load near the core count (its threads); well above it, others were running
    busy = max(load["start"], load["end"]) > result["cpu_count"] + 0.5
    return (
        f" (load average {load['start']:.1f} at the start, {load['end']:.1f} at the end"
        + ("; other work shared the CPUs, so the times per query are inflated" if busy else "")
        + f"; {result['wall_seconds'] / 60:.1f} min in all)"
    )


def _cell(r: dict) -> str:
    return (
        f"{_num(r['position_median'], 2)} / {_num(r['rotation_median'], 1)}° / {100 * r['success_rate']:.0f}%"
    )


def clean_table(result: dict) -> list[str]:
    u = result["units"]
    methods = result["methods"]
    lines = [
        (
            f"| method | position median ({u}) | rotation median (°) | success | registered | "
            "median over registered | ms / query (median wall; CPU) | memory |"
        ),
        "|---|---|---|---|---|---|---|---|",
    ]
    for m, cells in result["results"].items():
        r = cells["clean"]["0"]
        reg, reg_med = "100%", "-"
        if "registration_rate" in r:
            reg = f"{100 * r['registration_rate']:.0f}%"
            reg_med = (f"{_num(r['position_median_registered'], 3)} {u} / "
                       f"{_num(r['rotation_median_registered'], 2)}°")
        if m == "sift":
            mem = f"map {_mib(methods['sift']['map_folder_bytes'])} on disk"
        elif m == "posenet_map":
            mem = "model + map"
        else:
            p = methods["posenet"]
            mem = f"model {_mib(p['model_file_bytes'])} on disk ({_mib(p['parameter_bytes'])} of weights)"
        lines.append(
            f"| {LABELS[m]} | {_num(r['position_median'], 3)} | {_num(r['rotation_median'], 2)} | "
            f"{100 * r['success_rate']:.0f}% | {reg} | {reg_med} | {r['ms_per_query']:.1f}; "
            f"{r['cpu_ms_per_query']:.1f} | {mem} |"
        )
    return lines


def corruption_table(result: dict, corruption: str) -> list[str]:
    methods = list(result["results"])
    head = (
        "| level | "
        + " | ".join(LABELS[m] for m in methods)
        + (" | SIFT registered |" if "sift" in methods else " |")
    )
    lines = [head, "|---|" + "---|" * (len(methods) + ("sift" in methods))]
    levels = ["0"] + sorted(next(iter(result["results"].values()))[corruption], key=int)
    for level in levels:
        cells = [result["results"][m]["clean" if level == "0" else corruption][level] for m in methods]
        row = f"| {'clean' if level == '0' else level} | " + " | ".join(_cell(c) for c in cells)
        if "sift" in methods:
            row += f" | {100 * cells[methods.index('sift')]['registration_rate']:.0f}%"
        lines.append(row + " |")
    return lines


def markdown(result: dict) -> str:
    u = result["units"]
    t = result["success_threshold"]
    cfg = result["config"]
    methods = result["methods"]
    corruptions = [c for c in next(iter(result["results"].values())) if c != "clean"]
    lines = [
        f"# Robustness: {result['dataset']} [{result['split']}], {result['n_frames']} frames",
        "",
        (
            f"Model `{result['model']}`; seed {cfg['seed']}; {result['threads']} torch threads on "
            f"{result['cpu_count']} CPUs{_load(result)}. Errors in {u} and degrees; success = within {t['position']:g} {u} "
            f"and {t['rotation_deg']:g}°. A query the SIFT peer cannot register counts as a failure with infinite "
            "error (∞ median: more than half failed)."
        ),
    ]
    if "sift" in methods:
        s = methods["sift"]
        lines.append(
            f"SIFT peer: each frame alone against the model's map ({s['map_points3D']} points), the "
            f"{s['retrieve']} map images nearest by PoseNet's feature, PnP + RANSAC; PoseNet + map: the "
            f"peer's pose where it registers, PoseNet's where not; run on {s['n_queries']} of "
            f"{result['n_frames']} frames (`--peer-every {cfg['peer_every']}`). Under `zoom` both start from the "
            "map's camera (the new intrinsics are unknown to them, as to PoseNet) and estimate the focal "
            "length with the pose where that explains 1.25x the matches."
        )
    if "posenet_kalman" in result["results"]:
        lines.append(
            f"PoseNet + Kalman: reloc.stream.pose_filter along the {len(result['stretches'])} sequential "
            "stretches of the split, restarted at each."
        )
    lines += [
        "",
        "## Clean images",
        "",
        *clean_table(result),
        "",
        "## Per corruption (position median / rotation median / success)",
        "",
    ]
    for c in corruptions:
        lines += [f"### {c}", "", *corruption_table(result, c), ""]
    return "\n".join(lines)


def plot_severity(result: dict, path: str | Path) -> Path:
    """Median position and rotation error against severity (0 = clean), one column per corruption;
    an infinite median is drawn as an x on the top edge."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = result["results"]
    corruptions = [c for c in next(iter(res.values())) if c != "clean"]
    fig, axes = plt.subplots(
        2, len(corruptions), figsize=(2.6 * len(corruptions), 5.2), squeeze=False, sharey="row"
    )
    rows = (("position_median", f"median position error ({result['units']})"),
            ("rotation_median", "median rotation error (°)"))
    for col, c in enumerate(corruptions):
        for row, (key, label) in enumerate(rows):
            ax = axes[row, col]
            for m, cells in res.items():
                levels = [0] + sorted(int(k) for k in cells[c])
                vals = np.array(
                    [cells["clean"]["0"][key]] + [cells[c][str(k)][key] for k in levels[1:]], float
                )
                finite = np.isfinite(vals)
                ax.plot(np.array(levels)[finite], vals[finite], "o-", color=COLOURS[m], label=LABELS[m], ms=3)
                if (~finite).any():
                    ax.plot(
                        np.array(levels)[~finite],
                        np.ones((~finite).sum()),
                        "x",
                        color=COLOURS[m],
                        ms=8,
                        transform=ax.get_xaxis_transform(),
                        clip_on=False,
                    )
            ax.set_yscale("log")
            ax.grid(alpha=0.3, which="both")
            ax.set_xticks(range(6))
            if row == 0:
                ax.set_title(c)
            else:
                ax.set_xlabel("severity (0 = clean)")
            if col == 0:
                ax.set_ylabel(label)
    axes[0, 0].legend(fontsize=7, loc="upper left")
    fig.suptitle(
        "median error vs severity (x on the top edge: infinite, more than half the queries failed)",
        fontsize=9,
    )
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)
