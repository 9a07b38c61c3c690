"""Labelling on hard synthetic inputs: does ``reloc.label`` survive a four-fold symmetric object on a
repetitive floor (reloc/synth_orbit.py), where views 90 degrees apart look the same?

    python pipelines/label_synthetic.py orbit [--frames 600] [--size 640x480]   # a video, one turn
    python pipelines/label_synthetic.py ring  [--frames 47]  [--size 640x480]   # irregular stills
    ... --small                  # the size meant for tests: 240 frames (16 keyframes) / 16 stills, 320x240
    ... --keep DIR               # keep the input (DIR/orbit.mp4, DIR/ring/) and the dataset (DIR/label)

The input is rendered into a temporary folder (or DIR) and labelled with the default options
(``LabelConfig(overwrite=True)``: 2 keyframes per second of video, every still of a folder). The written poses
(OUT/poses.txt) are aligned to the truth with a similarity (Umeyama) over the registered frames; reported:
frames registered, camera-centre RMSE as % of the extent (largest side of the truth centres' bounding
box), rotation difference median / max, the reasons frames were left out, and for the orbit the largest
rotation and translation step between consecutive registered keyframes next to the truth's. A step is
a flip when it is over 3x the truth's step (rotation or translation) or its relative rotation is more
than 30 degrees off the truth's: where the orbit was folded onto a view 90 degrees away. A fold of the
whole orbit onto one quarter shows as an RMSE near 50 % of the extent and a small spread of the aligned
centres (RMS distance to their centroid) next to the truth's. A LabelError (the labeller refusing
the input) is reported, not raised: a refusal is an acceptable outcome.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from reloc.geometry import Pose, quat_conjugate, quat_multiply, rotation_error_deg, umeyama_sim3
from reloc.label.pipeline import LabelConfig, LabelError, label
from reloc.synthetic import orbit as synth_orbit

FULL = {"orbit": (600, (640, 480)), "ring": (47, (640, 480))}  # (frames or stills, size)
SMALL = {"orbit": (240, (320, 240)), "ring": (16, (320, 240))}
FLIP_FACTOR, FLIP_TURN_DEG = 3.0, 30.0


def parse_size(text: str) -> tuple[int, int]:
    w, h = text.lower().split("x")
    return int(w), int(h)


def read_poses(path: Path) -> dict[str, Pose]:
    """OUT/poses.txt: name x y z qw qx qy qz."""
    poses = {}
    for line in path.read_text().splitlines():
        if line and not line.startswith("#"):
            name, *values = line.split()
            v = np.array(values, float)
            poses[name] = Pose(v[:3], v[3:])
    return poses


def compare(ours: dict[str, Pose], truth: dict) -> dict:
    """Similarity-aligned errors of the registered frames, in input order (the names sort in it)."""
    keys = sorted(ours)
    ref = [truth[n] for n in keys]
    A, B = np.array([ours[n].position for n in keys]), np.array([p.position for p in ref])
    sim = umeyama_sim3(A, B)
    aligned = [sim.apply_pose(ours[n]) for n in keys]
    err = np.linalg.norm(np.array([p.position for p in aligned]) - B, axis=1)
    rot = np.array([rotation_error_deg(a, r) for a, r in zip(aligned, ref, strict=True)])
    extent = float(np.ptp(np.array([p.position for p in truth.values()]), axis=0).max())
    rmse = float(np.sqrt((err**2).mean()))
    return {"names": keys, "aligned": aligned, "truth": ref, "position_error": err, "rotation_error": rot,
            "rmse": rmse, "extent": extent, "rmse_pct_extent": 100 * rmse / extent,
            "spread": spread(sim.apply_points(A)), "truth_spread": spread(B)}


def spread(centres: np.ndarray) -> float:
    """RMS distance to the centroid: an orbit folded onto a quarter of itself aligns as a small cluster."""
    return float(np.sqrt(((centres - centres.mean(0)) ** 2).sum(1).mean()))


def steps(poses: list[Pose]) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (degrees) and translation between consecutive poses."""
    rot = np.array([rotation_error_deg(a, b) for a, b in itertools.pairwise(poses)])
    move = np.array([np.linalg.norm(b.position - a.position) for a, b in itertools.pairwise(poses)])
    return rot, move


def relative_rotation(a: Pose, b: Pose) -> Pose:
    """b's orientation seen from a: what a step turns, whatever the world frame."""
    return Pose(np.zeros(3), quat_multiply(quat_conjugate(a.quaternion), b.quaternion))


def flips(c: dict) -> list[str]:
    """Steps between consecutive registered keyframes unlike the truth's: over 3x its rotation or
    translation, or turning about another axis (relative rotation off by over 30 degrees). A fold onto a
    view 90 degrees away can keep the step sizes and still turn the wrong way."""
    (rot, move), (true_rot, true_move) = steps(c["aligned"]), steps(c["truth"])
    out = []
    for i in range(len(rot)):
        (a, b), (ta, tb) = c["aligned"][i:i + 2], c["truth"][i:i + 2]
        wrong_turn = rotation_error_deg(relative_rotation(a, b), relative_rotation(ta, tb))
        if (rot[i] > FLIP_FACTOR * true_rot[i] or move[i] > FLIP_FACTOR * true_move[i]
                or wrong_turn > FLIP_TURN_DEG):
            out.append(f"{c['names'][i]} -> {c['names'][i + 1]}: {rot[i]:.1f} deg (truth {true_rot[i]:.1f}), "
                       f"{move[i]:.2f} m (truth {true_move[i]:.2f}), turn off by {wrong_turn:.0f} deg")
    return out


def generate(mode: str, folder: Path, frames: int, size: tuple[int, int]) -> tuple[Path, dict]:
    """The input and its truth by dataset image name: reloc.label names video frame i frame_{i:06d}.jpg,
    stills keep their file name."""
    if mode == "orbit":
        video = folder / "orbit.mp4"
        poses = synth_orbit.write_orbit_video(video, frames, size)
        return video, {f"frame_{i:06d}.jpg": pose for i, pose in enumerate(poses)}
    stills = folder / "ring"
    return stills, synth_orbit.write_ring_of_stills(stills, frames, size)


def print_comparison(mode: str, report: dict, c: dict) -> None:
    print(f"registered            {report['registered']} / {report['frames']} "
          f"({100 * report['registered'] / report['frames']:.0f} %), models found {report['models_found']}")
    err = c["position_error"]
    print(f"centre RMSE (Sim3)    {c['rmse']:.3f} m = {c['rmse_pct_extent']:.1f} % of extent "
          f"{c['extent']:.2f} m (median {np.median(err):.3f}, max {err.max():.3f})")
    print(f"spread of the centres {c['spread']:.2f} m aligned, truth {c['truth_spread']:.2f} m")
    print(f"rotation difference   median {np.median(c['rotation_error']):.2f} deg, "
          f"max {c['rotation_error'].max():.2f} deg")
    if mode == "orbit":
        (rot, move), (true_rot, true_move) = steps(c["aligned"]), steps(c["truth"])
        print(f"largest step          {rot.max():.1f} deg, {move.max():.2f} m "
              f"(truth: {true_rot.max():.1f} deg, {true_move.max():.2f} m)")
        folds = flips(c)
        print(f"flips                 {len(folds)}" + "".join(f"\n  {f}" for f in folds))
    bad = [f"{n} ({e:.2f} m)" for n, e in zip(c["names"], c["position_error"]) if e > 0.05 * c["extent"]]
    listed = ", ".join(bad[:8]) + (f", ... ({len(bad) - 8} more)" if len(bad) > 8 else "")
    print(f"off by > 5 % extent   {len(bad)}" + (f": {listed}" if bad else ""))
    counts: dict[str, int] = {}
    for why in report["unregistered"].values():
        counts[why] = counts.get(why, 0) + 1
    for why, n in sorted(counts.items(), key=lambda kv: -kv[1]):
        print(f"not registered        {n} x {why}")
    if mode == "ring" and report["unregistered"]:
        print(f"  frames: {', '.join(sorted(report['unregistered']))}")


def run(mode: str, folder: Path, frames: int, size: tuple[int, int], allow_inconsistent: bool = False) -> None:
    t0 = time.perf_counter()
    source, truth = generate(mode, folder, frames, size)
    rendered = time.perf_counter() - t0
    print(f"== {mode}: {frames} {'video frames' if mode == 'orbit' else 'stills'}, {size[0]}x{size[1]}, "
          f"rendered in {rendered:.1f}s ==")
    out = folder / "label"
    t0 = time.perf_counter()
    try:
        report = label(source, out, LabelConfig(overwrite=True, allow_inconsistent=allow_inconsistent))
    except LabelError as e:
        print(f"refused (LabelError) after {time.perf_counter() - t0:.1f}s: {e}")
        return
    print_comparison(mode, report, compare(read_poses(out / "poses.txt"), truth))
    print(f"label wall time       {time.perf_counter() - t0:.1f}s; CPU "
          f"{report['cpu_seconds']['total']:.0f}s; stages " +
          ", ".join(f"{k} {v:.0f}s" for k, v in report["seconds"].items() if k != "total"))
    print(f"load average          {' '.join(f'{v:.2f}' for v in os.getloadavg())}; {os.cpu_count()} cores")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mode", choices=("orbit", "ring"))
    p.add_argument("--small", action="store_true", help="the size meant for tests")
    p.add_argument("--frames", type=int, help="video frames at 30 fps (orbit) or stills (ring)")
    p.add_argument("--size", type=parse_size, help="image size WxH")
    p.add_argument("--keep", type=Path, help="write the input and the dataset here instead of a temp folder")
    p.add_argument("--allow-inconsistent", action="store_true", help="reloc.label --allow-inconsistent")
    args = p.parse_args()
    frames, size = (SMALL if args.small else FULL)[args.mode]
    frames, size = args.frames or frames, args.size or size
    if args.keep:
        args.keep.mkdir(parents=True, exist_ok=True)
        run(args.mode, args.keep, frames, size, args.allow_inconsistent)
    else:
        with tempfile.TemporaryDirectory(prefix="label_synthetic_") as tmp:
            run(args.mode, Path(tmp), frames, size, args.allow_inconsistent)
    return 0


if __name__ == "__main__":
    from reloc.log import configure

    configure()  # progress bars and messages on stderr
    sys.exit(main())
