"""Streaming speed and accuracy from the same runs, on the CPU it runs on: clips made here (H.264, 30 fps, in a
temporary folder) through the whole reloc.run pipeline (PyAV decoding, preprocessing, PoseNet, refinement
against the model's map, Kalman filter, JPEG images + poses + errors + latencies logged to an .rrd):

    rooftop-test   the 70 rooftop test frames (7 stretches of 10) back to back: frames the model and its
                   map never saw, ~47 px apart (a 2 Hz capture played at 30 fps)
    rooftop-walk   all 302 frames of the walk (77 % of them the map's own images)
    demo           the demo's smooth test video and its model (python -m reloc.run makes them, cached)

each at 480x270 and upscaled to 1920x1080 (a phone's resolution), PoseNet alone and refined, offline (every
frame, as fast as the CPU allows) and live (--live: frames at 30 fps, the newest only, map localisation
never waited for).

    python pipelines/bench_run.py [--model runs/rooftop/model.pt] [--clips rooftop-test,rooftop-walk,demo]
                                  [--sizes 480x270,1920x1080] [--modes offline,live] [--json out.json]

Prints one table row per run: frames streamed and dropped for arriving late, frames/s, latency (offline: a
frame's time in the loop; live: from its arrival to its pose) p50 / p95 / p99 / max, the model alone, and the
fused output's median errors. Prints the CPU model and the load average, since other jobs skew every number.
Recipe: `just bench-run`.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np
from common import ROOT, cpu_model, default_model  # also puts the project root on sys.path

from reloc.datasets import open_dataset
from reloc.posenet.checkpoint import load_checkpoint
from reloc.posenet.predict import Predictor
from reloc.posenet.preprocess import load_rgb
from reloc.stream.refine import SOURCES
from reloc.stream.relocalize import RunOptions, load_map, run
from reloc.stream.sources import VideoSource
from reloc.stream.timing import streaming_threads
from reloc.stream.tum import WithGroundTruth, read_tum, write_tum

FPS = 30
SIZES = {"480x270": (480, 270), "1920x1080": (1920, 1080)}


def encode(images, poses, size: tuple[int, int], folder: Path, name: str) -> tuple[Path, Path]:
    """``images`` (RGB) resized to ``size`` as an H.264 video at 30 fps, and their poses as its TUM truth."""
    import av

    video = folder / f"{name}_{size[0]}x{size[1]}.mp4"
    with av.open(str(video), "w") as out:
        stream = out.add_stream("libx264", rate=FPS, options={"crf": "20"})
        stream.width, stream.height, stream.pix_fmt = *size, "yuv420p"
        stream.time_base = Fraction(1, FPS)
        for i, rgb in enumerate(images):
            if rgb.shape[1::-1] != size:
                rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_CUBIC)
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
            frame.pts = i
            out.mux(stream.encode(frame))
        out.mux(stream.encode())
    truth = write_tum(folder / f"{name}_truth.txt", [i / FPS for i in range(len(poses))], poses)
    return video, truth


def clip_frames(name: str, rooftop: Path):
    """(RGB images, true poses, model) of a clip."""
    if name == "demo":
        from reloc import demo

        scene, model = demo.prepare()
        _, poses = read_tum(scene / "test_groundtruth.txt")  # one pose per video frame
        images = [f.rgb for f in VideoSource(scene / "test.mp4")]
        return images[:len(poses)], poses[:len(images)], model
    split = {"rooftop-test": "test", "rooftop-walk": "all"}[name]
    frames = open_dataset(rooftop, split).frames
    return [load_rgb(f.image_path) for f in frames], [f.pose for f in frames], None


def model_alone_ms(ckpt, model: Path, image: np.ndarray, repeats: int = 40) -> dict[str, float]:
    """Milliseconds per forward pass at batch 1 (preprocessing excluded), as reloc.run runs the model."""
    predictor = Predictor.from_checkpoint(ckpt, False, "auto", model, streaming_threads())
    batch = predictor.preprocess(image)
    for _ in range(5):
        predictor.infer(batch)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        predictor.infer(batch)
        times.append(1000 * (time.perf_counter() - t0))
    return {"p50": float(np.percentile(times, 50)), "p95": float(np.percentile(times, 95))}


def stream(ckpt, model: Path, video: Path, truth: Path, refined: bool, live: bool, rrd: Path) -> dict:
    source = WithGroundTruth(VideoSource(video), *read_tum(truth))
    the_map = load_map(str(model), None, "map") if refined else None
    summary, _ = run(ckpt, source, RunOptions(out=rrd, map=the_map, live=live), str(model))
    summary["rrd_bytes_per_frame"] = rrd.stat().st_size / max(summary["frames"], 1)
    return summary


def row(name: str, s: dict, alone: dict) -> str:
    total = s["latency_ms"]["total"]
    lat = " / ".join(f"{total[k]:.0f}" for k in ("p50", "p95", "p99", "max"))
    return (f"| {name} | {s['frames']} | {s['frames_late_dropped']} | {s['fps']:.1f} | {lat} | "
            f"{alone['p50']:.1f} | {s['position_median_filtered']:.3f} {s['units']} / "
            f"{s['rotation_median_filtered']:.2f}° | " + " / ".join(f"{100 * s['source_share'].get(k, 0):.0f}"
                                                             for k in SOURCES) + " % |")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, help="the rooftop model (default: runs/rooftop/model.pt)")
    p.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "rooftop")
    p.add_argument("--clips", default="rooftop-test,rooftop-walk,demo")
    p.add_argument("--sizes", default=",".join(SIZES))
    p.add_argument("--modes", default="offline,live")
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    rooftop_model = args.model or default_model()
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; load average before: "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    results = {"cpu": cpu_model(), "cpu_count": os.cpu_count(), "load_before": os.getloadavg(), "runs": {}}
    print("| clip, size, refinement, mode | frames | dropped late | fps | latency p50 / p95 / p99 / max ms "
          "| model alone ms | fused median | map / projected / tracked / PoseNet |\n|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for clip in args.clips.split(","):
            images, poses, model = clip_frames(clip, args.data)
            model = model or rooftop_model
            ckpt = load_checkpoint(model)
            alone = model_alone_ms(ckpt, model, images[0])
            for size_name in args.sizes.split(","):
                video, truth = encode(images, poses, SIZES[size_name], folder, clip)
                for refined in (False, True):
                    for mode in args.modes.split(","):
                        name = f"{clip}, {size_name}, {'refined' if refined else 'PoseNet only'}, {mode}"
                        s = stream(ckpt, model, video, truth, refined, mode == "live", folder / "bench.rrd")
                        results["runs"][name] = s | {"model_alone_ms": alone}
                        print(row(name, s, alone), flush=True)
    results["load_after"] = os.getloadavg()
    print(f"load average after: {' '.join(f'{x:.2f}' for x in results['load_after'])}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    from reloc.log import configure

    configure(quiet=True)  # the measurements only, no progress bars
    raise SystemExit(main())
