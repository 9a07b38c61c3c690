"""Streaming speed: the 302 rooftop frames as a 480x270 H.264 video (made here, in a temporary folder) through
the whole reloc.run pipeline (PyAV decoding in a background thread, preprocessing, PoseNet, Kalman filter,
JPEG images + poses + errors + latencies logged to an .rrd) on this machine's CPU.

    python pipelines/bench_run.py [--model runs/rooftop/model.pt] [--variants fp32,bf16] [--threads N]
                                  [--jpeg-quality 75] [--json out.json]

Reports per variant: end-to-end frames/s, per-stage latency p50/p95 (ms), .rrd bytes per frame; and the
model alone (batch 1, fp32 vs bf16 autocast). Prints the load average, since other jobs skew every number.
Recipe: `just bench-run`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from fractions import Fraction
from pathlib import Path

import numpy as np
import torch
from common import ROOT, default_model  # also puts the project root on sys.path

from reloc.checkpoint import load_checkpoint
from reloc.datasets import open_dataset
from reloc.predict import Predictor
from reloc.preprocess import load_rgb
from reloc.run import RunOptions, run
from reloc.stream.sources import VideoSource
from reloc.stream.timing import streaming_threads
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


def model_only(ckpt, image: np.ndarray, repeats: int = 40) -> dict[str, float]:
    """Milliseconds per forward pass at batch 1 (preprocessing excluded), fp32 and bf16 autocast."""
    out = {}
    for bf16 in (False, True):
        p = Predictor(ckpt.model, ckpt.preprocessor(), bf16=bf16)
        batch = p.preprocessor.center(image)
        for _ in range(5):
            p.forward(batch)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            p.forward(batch)
            times.append(1000 * (time.perf_counter() - t0))
        out["bf16" if bf16 else "fp32"] = float(np.median(times))
    return out


def stream_once(ckpt, video: Path, truth: Path, folder: Path, variant: str, jpeg_quality: int) -> dict:
    from reloc.stream.tum import read_tum

    rrd = folder / f"bench_{variant}.rrd"
    source = WithGroundTruth(VideoSource(video), *read_tum(truth))
    summary, _ = run(ckpt, source, RunOptions(out=rrd, bf16=variant == "bf16", jpeg_quality=jpeg_quality,
                                              quiet=True, threads=torch.get_num_threads()), "bench")
    summary["rrd_bytes"] = rrd.stat().st_size
    summary["rrd_bytes_per_frame"] = rrd.stat().st_size / max(summary["frames"], 1)
    return summary


def report(variant: str, s: dict) -> str:
    lat = " | ".join(f"{v['p50']:.1f} / {v['p95']:.1f}" for v in s["latency_ms"].values())
    return (f"| {variant} | {s['frames']} | {s['fps']:.1f} | {lat} | {s['rrd_bytes_per_frame'] / 1024:.1f} KiB |")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path)
    p.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "rooftop")
    p.add_argument("--variants", default="fp32,bf16", help="comma-separated: fp32, bf16")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: all cores but one, as reloc.run)")
    p.add_argument("--jpeg-quality", type=int, default=75)
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    torch.set_num_threads(args.threads or streaming_threads())
    model = args.model or default_model()
    ckpt = load_checkpoint(model)
    print(f"model {model}; torch threads {torch.get_num_threads()}; {os.cpu_count()} CPUs; "
          f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    results = {"model": str(model), "threads": torch.get_num_threads(), "load_before": os.getloadavg()}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        video, truth, n = make_video(args.data, folder)
        print(f"video: {n} frames, 480x270, {video.stat().st_size / 1024:.0f} KiB")
        results["model_only_ms"] = model_only(ckpt, load_rgb(open_dataset(args.data, "test").frames[0].image_path))
        print("model alone, batch 1: " + ", ".join(f"{k} {v:.1f} ms" for k, v in results["model_only_ms"].items()))
        stages = None
        rows = []
        for variant in args.variants.split(","):
            s = stream_once(ckpt, video, truth, folder, variant, args.jpeg_quality)
            results[variant] = s
            stages = list(s["latency_ms"])
            rows.append(report(variant, s))
    print(f"\n| variant | frames | fps | {' | '.join(f'{k} p50 / p95 ms' for k in stages)} | .rrd per frame |")
    print("|---" * (len(stages) + 4) + "|")
    print("\n".join(rows))
    results["load_after"] = os.getloadavg()
    print(f"load average after: {' '.join(f'{x:.2f}' for x in results['load_after'])}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
