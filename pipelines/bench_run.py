"""Streaming speed: the 302 rooftop frames as a 480x270 H.264 video (made here, in a temporary folder) through
the whole reloc.run pipeline (PyAV decoding in a background thread, preprocessing, PoseNet, refinement
against the model's map, Kalman filter, JPEG images + poses + errors + latencies logged to an .rrd) on this
machine's CPU, for each inference backend side by side in one run, PoseNet only and refined (when the model
has a map).

    python pipelines/bench_run.py [--model runs/rooftop/model.pt] [--backends torch,onnxruntime] [--threads 0]
                                  [--jpeg-quality 75] [--json out.json]

Reports per backend (and thread count): the model alone at batch 1 (ms p50/p95, preprocessing excluded), the
end-to-end frames/s, per-stage latency p50/p95 (ms) and .rrd bytes per frame. ``torch-bf16`` is torch with
bf16 autocast. Prints the CPU model and the load average, since other jobs skew every number.
Recipe: `just bench-run`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from fractions import Fraction
from pathlib import Path

import numpy as np
import torch
from common import ROOT, default_model  # also puts the project root on sys.path

from reloc.datasets import open_dataset
from reloc.posenet.checkpoint import load_checkpoint
from reloc.posenet.predict import Predictor
from reloc.posenet.preprocess import load_rgb
from reloc.stream.map_store import Map
from reloc.stream.relocalize import RunOptions, load_map, run
from reloc.stream.sources import VideoSource
from reloc.stream.timing import STAGES, streaming_threads
from reloc.stream.tum import WithGroundTruth, write_tum

FPS = 30


def make_video(data: Path, folder: Path) -> tuple[Path, Path, int]:
    """All frames of the walk in order as an H.264 video at 30 fps, and its ground truth (TUM)."""
    import av

    ds = open_dataset(data, "all")
    video = folder / "rooftop_480x270.mp4"
    with av.open(str(video), "w") as out:
        stream = out.add_stream("libx264", rate=FPS, options={"crf": "20"})
        stream.width, stream.height, stream.pix_fmt = 480, 270, "yuv420p"
        stream.time_base = Fraction(1, FPS)
        for i, frame in enumerate(ds.frames):
            f = av.VideoFrame.from_ndarray(load_rgb(frame.image_path), format="rgb24")
            f.pts = i
            out.mux(stream.encode(f))
        out.mux(stream.encode())
    truth = write_tum(folder / "rooftop_groundtruth.txt", [i / FPS for i in range(len(ds))],
                      [f.pose for f in ds.frames])
    return video, truth, len(ds)


BACKENDS = {"torch": ("torch", False), "torch-bf16": ("torch", True), "onnxruntime": ("onnxruntime", False)}


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
    except OSError:
        return "unknown CPU"
    return next((line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name")),
                "unknown CPU")


def percentiles(ms: list[float]) -> dict[str, float]:
    return {"p50": float(np.percentile(ms, 50)), "p95": float(np.percentile(ms, 95))}


def model_only(predictor: Predictor, image: np.ndarray, repeats: int = 60) -> dict[str, float]:
    """Milliseconds per forward pass at batch 1 (preprocessing excluded)."""
    batch = predictor.preprocess(image)
    for _ in range(5):
        predictor.infer(batch)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        predictor.infer(batch)
        times.append(1000 * (time.perf_counter() - t0))
    return percentiles(times)


def stream_once(ckpt, model: Path, video: Path, truth: Path, folder: Path, variant: str, threads: int,
                jpeg_quality: int, the_map: Map | None) -> dict:
    from reloc.stream.tum import read_tum

    backend, bf16 = BACKENDS[variant]
    rrd = folder / f"bench_{variant}.rrd"
    source = WithGroundTruth(VideoSource(video), *read_tum(truth))
    summary, _ = run(ckpt, source, RunOptions(out=rrd, bf16=bf16, jpeg_quality=jpeg_quality,
                                              threads=threads, backend=backend, map=the_map), str(model))
    summary["rrd_bytes"] = rrd.stat().st_size
    summary["rrd_bytes_per_frame"] = rrd.stat().st_size / max(summary["frames"], 1)
    return summary


def bench_variant(ckpt, model: Path, image: np.ndarray, video: Path, truth: Path, folder: Path, variant: str,
                  threads: int, jpeg_quality: int, the_map: Map | None) -> dict[str, dict]:
    """The model alone, then the whole stream PoseNet only and (with a map) refined, with one backend on
    ``threads`` threads."""
    backend, bf16 = BACKENDS[variant]
    torch.set_num_threads(threads)
    predictor = Predictor.from_checkpoint(ckpt, bf16, backend, model, threads)
    alone = model_only(predictor, image)
    maps = {"PoseNet only": None, **({"refined": the_map} if the_map is not None else {})}
    return {mode: {"model_only_ms": alone, **stream_once(ckpt, model, video, truth, folder, variant, threads,
                                                         jpeg_quality, m)} for mode, m in maps.items()}


def report(name: str, s: dict, stages: list[str]) -> str:
    lat = " | ".join(f"{s['latency_ms'][k]['p50']:.1f} / {s['latency_ms'][k]['p95']:.1f}" if k in s["latency_ms"]
                     else "-" for k in stages)
    alone = s["model_only_ms"]
    return (f"| {name} | {alone['p50']:.1f} / {alone['p95']:.1f} | {s['frames']} | {s['fps']:.1f} | {lat} "
            f"| {s['rrd_bytes_per_frame'] / 1024:.1f} KiB |")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path)
    p.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "rooftop")
    p.add_argument("--backends", default="torch,onnxruntime", help=f"comma-separated: {', '.join(BACKENDS)}")
    p.add_argument("--threads", default="0", help="comma-separated model thread counts to compare "
                   "(0: all cores but one, as reloc.run)")
    p.add_argument("--jpeg-quality", type=int, default=75)
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    model = args.model or default_model()
    ckpt = load_checkpoint(model)
    thread_counts = [int(t) or streaming_threads() for t in args.threads.split(",")]
    print(f"model {model}; CPU: {cpu_model()}, {os.cpu_count()} cores; "
          f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    results = {"model": str(model), "cpu": cpu_model(), "cpu_count": os.cpu_count(), "load_before": os.getloadavg()}
    image = load_rgb(open_dataset(args.data, "test").frames[0].image_path)
    the_map = load_map(str(model), None, None)  # the model's map, when it has one
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        video, truth, n = make_video(args.data, folder)
        print(f"video: {n} frames, 480x270, {video.stat().st_size / 1024:.0f} KiB")
        for variant in args.backends.split(","):
            for threads in thread_counts:
                for mode, s in bench_variant(ckpt, model, image, video, truth, folder, variant, threads,
                                             args.jpeg_quality, the_map).items():
                    results[f"{variant}, {threads} thread{'s' if threads > 1 else ''}, {mode}"] = s
    runs = {k: v for k, v in results.items() if isinstance(v, dict) and "latency_ms" in v}
    stages = [k for k in STAGES if any(k in s["latency_ms"] for s in runs.values())]
    rows = [report(name, s, stages) for name, s in runs.items()]
    print(f"\n| backend | model alone p50 / p95 ms | frames | fps | {' | '.join(f'{k} p50 / p95 ms' for k in stages)} "
          "| .rrd per frame |")
    print("|---" * (len(stages) + 5) + "|")
    print("\n".join(rows))
    results["load_after"] = os.getloadavg()
    print(f"load average after: {' '.join(f'{x:.2f}' for x in results['load_after'])}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    from reloc.log import configure

    configure(quiet=True)  # the measurements only, no progress bars
    sys.exit(main())
