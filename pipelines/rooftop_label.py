"""Acceptance of automatic labelling on the rooftop walk: does ``reloc.label`` recover the reference poses?

    python pipelines/rooftop_label.py folder [--out datasets/rooftop_label]
    python pipelines/rooftop_label.py video  [--out DIR]      # encodes the frames to a video first
    python pipelines/rooftop_label.py check DATASET            # only compare an existing output
    ... folder|video --known-intrinsics                         # the capture's calibration, as a user gives it

``folder`` labels ../shared/data/rooftop/images (302 frames, 480x270) as an image folder; ``video`` encodes
those frames into an H.264 video at 10 fps in a temporary folder and labels it with ``--fps 10`` (the
sharpest frame of each 0.1 s window = every frame; video frame k is frame_{k+1:05d}.png). Both then align
our camera centres to the reference ``transforms.json`` centres with a similarity (Umeyama) and report:
frames registered, camera-centre RMSE (absolute and as % of the scene extent = the largest side of the
reference centres' bounding box), median / max rotation difference, reprojection error, points, timings,
and the machine load (`uptime`) next to the wall time, since the CPU is shared.
Pass (issue 15): >= 98 % of the frames registered and within 2 % of the extent of the reference, RMSE
<= 1 % of the extent, median rotation difference <= 1 degree. ``--repeat 3`` labels three times and
reports how far the runs' camera centres are apart (aligned to each other, % of the extent); each run is
a new process.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import queue
import re
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from reloc.datasets import open_dataset
from reloc.geometry import rotation_error_deg, umeyama_sim3
from reloc.label.pipeline import LabelConfig, LabelError, label
from reloc.label.sfm import SfmOptions

REFERENCE = ROOT.parent / "shared" / "data" / "rooftop"
VIDEO_FPS = 10


def load_average() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def encode_video(images: list[Path], path: Path, fps: int = VIDEO_FPS) -> Path:
    """H.264 (yuv420p, crf 18): what a phone would give, not a lossless copy."""
    import av

    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps, options={"crf": "18"})
        first = cv2.imread(str(images[0]))
        stream.height, stream.width = first.shape[:2]
        stream.pix_fmt = "yuv420p"
        for image in images:
            rgb = cv2.cvtColor(cv2.imread(str(image)), cv2.COLOR_BGR2RGB)
            for packet in stream.encode(av.VideoFrame.from_ndarray(rgb, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def known_intrinsics() -> dict:
    """The reference calibration as --camera-model OPENCV --camera-params would give it."""
    meta = json.loads((REFERENCE / "transforms.json").read_text())
    k = 480 / meta["w"]  # the shared frames are the capture downscaled to 480x270
    params = [meta["fl_x"] * k, meta["fl_y"] * k, meta["cx"] * k, meta["cy"] * k,
              meta["k1"], meta["k2"], meta["p1"], meta["p2"]]
    return {"camera_model": "OPENCV", "camera_params": ",".join(f"{v:.6g}" for v in params)}


def reference_name(name: str, from_video: bool) -> str:
    """Our image name -> the reference file name."""
    if not from_video:
        return Path(name).name
    index = int(re.search(r"frame_(\d+)", name).group(1))
    return f"frame_{index + 1:05d}.png"


def compare(dataset: Path, from_video: bool, total: int) -> dict:
    ref = {Path(f.name).name: f.pose for f in open_dataset(REFERENCE, "all").frames}
    ours = {reference_name(f.name, from_video): f.pose for f in open_dataset(dataset, "all").frames}
    names = sorted(ours)
    A, B = np.array([ours[n].position for n in names]), np.array([ref[n].position for n in names])
    sim = umeyama_sim3(A, B)
    err = np.linalg.norm(sim.apply_points(A) - B, axis=1)
    rot = np.array([rotation_error_deg(sim.apply_pose(ours[n]), ref[n]) for n in names])
    extent = float(np.ptp(np.array([p.position for p in ref.values()]), axis=0).max())
    rmse = float(np.sqrt((err**2).mean()))
    out = {
        "registered": len(names), "frames": total, "registered_pct": 100 * len(names) / total,
        "rmse": rmse, "extent": extent, "rmse_pct_extent": 100 * rmse / extent,
        "position_error_median": float(np.median(err)), "position_error_max": float(err.max()),
        "rotation_diff_median_deg": float(np.median(rot)), "rotation_diff_max_deg": float(rot.max()),
        "within_2pct": int((err <= 0.02 * extent).sum()),
    }
    out["within_2pct_pct"] = 100 * out["within_2pct"] / total
    out["pass"] = bool(out["within_2pct_pct"] >= 98 and out["rmse_pct_extent"] <= 1
                       and out["rotation_diff_median_deg"] <= 1)
    return out


def agreement(runs: list[Path], from_video: bool, extent: float) -> dict:
    """How far apart the camera centres of repeated runs are: each run aligned (Sim3) to the first on
    the frames both registered; the largest centre difference, in % of the reference extent."""
    def centres(dataset: Path) -> dict:
        return {reference_name(f.name, from_video): f.pose.position for f in open_dataset(dataset, "all").frames}

    first = centres(runs[0])
    out = {"runs": len(runs), "registered": [len(first)], "max_difference_pct_extent": []}
    for run in runs[1:]:
        other = centres(run)
        names = sorted(set(first) & set(other))
        A, B = np.array([other[n] for n in names]), np.array([first[n] for n in names])
        diff = np.linalg.norm(umeyama_sim3(A, B).apply_points(A) - B, axis=1)
        out["registered"].append(len(other))
        out["max_difference_pct_extent"].append(float(100 * diff.max() / extent))
    return out


def print_result(mode: str, result: dict, report: dict | None) -> None:
    print(f"\n== rooftop labelling, {mode} ==")
    print(f"registered            {result['registered']} / {result['frames']} "
          f"({result['registered_pct']:.1f} %)")
    print(f"centre RMSE (Sim3)    {result['rmse']:.4f} units = {result['rmse_pct_extent']:.3f} % of extent "
          f"{result['extent']:.2f} (median {result['position_error_median']:.4f}, max "
          f"{result['position_error_max']:.4f})")
    print(f"within 2 % of extent  {result['within_2pct']} / {result['frames']} ({result['within_2pct_pct']:.1f} %)")
    print(f"rotation difference   median {result['rotation_diff_median_deg']:.3f} deg, max "
          f"{result['rotation_diff_max_deg']:.3f} deg")
    if report:
        print(f"reprojection error    {report['mean_reprojection_error_px']:.3f} px, "
              f"{report['points3D']} points, models {report['models_found']}")
        print("wall time             " + ", ".join(f"{k} {v:.0f}s" for k, v in report["seconds"].items()))
        if "cpu_seconds" in report:
            print("CPU time (all processes) " + ", ".join(f"{k} {v:.0f}s" for k, v in report["cpu_seconds"].items()))
        print(f"load average          {result['load_before']} (before), {result['load_after']} (after); "
              f"{os.cpu_count()} cores")
    if "repeatability" in result:
        r = result["repeatability"]
        print(f"repeatability         {r['runs']} runs, registered {r['registered']}, largest centre "
              f"difference to run 1: {', '.join(f'{v:.3f}' for v in r['max_difference_pct_extent'])} % of extent")
    print("PASS" if result["pass"] else "FAIL")


def label_once(source: Path, out: Path, cfg: LabelConfig, errors) -> None:
    try:
        label(source, out, cfg)
    except LabelError as e:
        errors.put(str(e))


def label_in_new_process(source: Path, out: Path, cfg: LabelConfig) -> str | None:
    """Each run in a process of its own, as a user's runs are: repeats measure what a user sees, not
    what one process remembers of an earlier call. Returns reloc.label's refusal, or None."""
    context = multiprocessing.get_context("spawn")
    errors = context.Queue()
    process = context.Process(target=label_once, args=(source, out, cfg, errors))
    process.start()
    process.join()
    if process.exitcode != 0:
        return f"the labelling process exited with code {process.exitcode}"
    try:
        return errors.get(timeout=1)
    except queue.Empty:
        return None


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mode", choices=("folder", "video", "check"))
    p.add_argument("dataset", nargs="?", help="with 'check': the dataset folder to compare")
    p.add_argument("--out", type=Path, help="output dataset (default: datasets/rooftop_label for folder, a "
                   "temporary folder for video)")
    p.add_argument("--threads", type=int, default=SfmOptions.threads,
                   help="COLMAP threads per worker process (reloc.label --threads; workers: one per core)")
    p.add_argument("--known-intrinsics", action="store_true",
                   help="give the capture's calibration (transforms.json, scaled to 480x270) as a user would "
                        "with --camera-model OPENCV --camera-params; default: estimated")
    p.add_argument("--allow-inconsistent", action="store_true", help="reloc.label --allow-inconsistent")
    p.add_argument("--repeat", type=int, default=1, help="label this many times and compare the runs")
    p.add_argument("--json", type=Path, help="write the numbers here")
    args = p.parse_args()
    images = sorted((REFERENCE / "images").glob("frame_*.png"))
    report, result = None, None
    load_before = load_average()
    if args.mode == "check":
        dataset = Path(args.dataset)
        meta = json.loads((dataset / "label.json").read_text()) if (dataset / "label.json").is_file() else {}
        from_video = Path(meta.get("source", "")).is_file() or bool(re.search(r"frame_\d{6}", str(
            next((dataset / "images").iterdir()))))
        result = compare(dataset, from_video, meta.get("frames", len(images)))
        report = meta or None
    else:
        camera = known_intrinsics() if args.known_intrinsics else {}
        cfg = LabelConfig(fps=VIDEO_FPS if args.mode == "video" else 2.0, overwrite=True,
                          allow_inconsistent=args.allow_inconsistent,
                          sfm=SfmOptions(threads=args.threads, **camera))
        with tempfile.TemporaryDirectory(prefix="rooftop_label_") as tmp:
            if args.mode == "folder":
                source, out = REFERENCE / "images", args.out or ROOT / "datasets" / "rooftop_label"
            else:
                t0 = time.perf_counter()
                source = encode_video(images, Path(tmp) / "rooftop.mp4")
                print(f"encoded {len(images)} frames into {source} in {time.perf_counter() - t0:.1f}s")
                out = args.out or Path(tmp) / "rooftop_label_video"
            runs = []
            for k in range(args.repeat):
                run_out = out if k == 0 else out.with_name(f"{out.name}_run{k + 1}")
                error = label_in_new_process(source, run_out, cfg)
                if error:
                    print(f"reloc.label refused: {error}")
                    return 1
                report = json.loads((run_out / "label.json").read_text())
                runs.append(run_out)
            result = compare(out, args.mode == "video", report["frames"])
            if len(runs) > 1:
                result["repeatability"] = agreement(runs, args.mode == "video", result["extent"])
    result.update(mode=args.mode, known_intrinsics=args.known_intrinsics,
                  load_before=load_before, load_after=load_average(),
                  seconds=report.get("seconds") if report else None,
                  cpu_seconds=report.get("cpu_seconds") if report else None)
    print_result(args.mode, result, report)
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    return 0 if result["pass"] else 1


if __name__ == "__main__":
    from reloc.log import configure

    configure()  # progress bars and messages on stderr
    sys.exit(main())
