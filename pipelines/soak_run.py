"""Long-run check: a synthetic 1080p video of N minutes (made in a temporary folder from the rooftop frames,
panned and cycled) streamed through reloc.run's pipeline, with the process's resident memory and the frame
rate sampled at every minute of video (every 10 s for a video shorter than 6 minutes), and the .rrd verified at
the end.

    python pipelines/soak_run.py [--minutes 10] [--model runs/rooftop/model.pt] [--backend auto]
                                 [--record-size 640] [--jpeg-quality 75] [--json out.json]

Passes (exit 0) when resident memory grows by less than 50 MB from the first sample to the last, the last
interval's frame rate is within 10 % of the first's, and ``rerun rrd verify`` accepts the recording.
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

import cv2
import numpy as np
from common import ROOT, default_model  # also puts the project root on sys.path

from reloc.datasets import open_dataset
from reloc.posenet.checkpoint import load_checkpoint
from reloc.posenet.preprocess import load_rgb
from reloc.stream.recording import RECORD_SIZE
from reloc.stream.relocalize import RunOptions, run
from reloc.stream.sources import Source, VideoSource

FPS = 30
SIZE = (1920, 1080)
MAX_GROWTH_MB = 50.0
MAX_FPS_DROP = 0.10


def synthetic_frame(walk: list[np.ndarray], i: int) -> np.ndarray:
    """Frame ``i``: the walk's frames in order, forwards then backwards, upscaled to 1080p and panned a
    little, so that consecutive frames differ as in a real video (the encoder cannot repeat blocks)."""
    n = len(walk)
    k = i % (2 * n - 2)
    small = walk[k if k < n else 2 * n - 2 - k]
    zoom = 1.05 * SIZE[0] / small.shape[1]  # upscale and pan in one warp: the video is made fast
    shift = 8 * np.sin(i / 20.0)
    warp = np.float32([[zoom, 0, -0.025 * SIZE[0] + shift], [0, zoom, -0.025 * SIZE[1]]])
    return cv2.warpAffine(small, warp, SIZE, flags=cv2.INTER_LINEAR)


def encode(walk: list[np.ndarray], path: Path, n_frames: int) -> Path:
    import av

    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=FPS, options={"crf": "28", "preset": "ultrafast"})  # no B-frames
        stream.width, stream.height, stream.pix_fmt = *SIZE, "yuv420p"
        stream.time_base = Fraction(1, FPS)
        for i in range(n_frames):
            frame = av.VideoFrame.from_ndarray(synthetic_frame(walk, i), format="rgb24")
            frame.pts = i
            out.mux(stream.encode(frame))
        out.mux(stream.encode())
    return path


def make_video(data: Path, path: Path, minutes: float) -> Path:
    """One pass of the walk there and back (about 20 s) encoded once, its packets then repeated with shifted
    timestamps up to ``minutes``: encoding 1080p is slower than streaming it, repeating packets is not."""
    import av

    walk = [load_rgb(f.image_path) for f in open_dataset(data, "all").frames]
    total = round(minutes * 60 * FPS)
    segment = encode(walk, path.with_name("segment.mp4"), min(total, 2 * len(walk) - 2))
    with av.open(str(path), "w") as out:
        written = 0
        while written < total:
            with av.open(str(segment)) as src:
                if written == 0:
                    stream = out.add_stream_from_template(src.streams.video[0])
                step = src.streams.video[0].time_base  # packet timestamps are in the stream's time base
                offset = round(written / FPS / step)
                for packet in src.demux(src.streams.video[0]):
                    if packet.dts is None or written >= total:
                        continue
                    packet.pts, packet.dts = packet.pts + offset, packet.dts + offset
                    packet.stream = stream
                    out.mux(packet)
                    written += 1
    return path


def resident_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


class Sampler(Source):
    """Passes the video's frames through, noting every ``interval_s`` of video time the process's resident
    memory and the frames per second (wall clock) of the interval that ended."""

    def __init__(self, source: Source, interval_s: float):
        self.source = source
        self.interval_s = interval_s
        self.description, self.fps, self.intrinsics = source.description, source.fps, source.intrinsics
        self.has_truth, self.length = source.has_truth, source.length
        self.samples: list[dict] = []

    def __iter__(self):
        per_interval = round(self.interval_s * self.fps)
        start = time.perf_counter()
        for n, frame in enumerate(self.source, 1):
            yield frame
            if n % per_interval == 0:
                now = time.perf_counter()
                self.samples.append({"video_s": n / self.fps, "resident_mb": resident_mb(),
                                     "fps": per_interval / (now - start)})
                start = now

    def decode_within(self, needs) -> None:
        self.source.decode_within(needs)

    def close(self) -> None:
        self.source.close()


def verify(rrd: Path) -> tuple[bool, str]:
    rerun = Path(sys.executable).parent / "rerun"
    out = subprocess.run([str(rerun), "rrd", "verify", str(rrd)], capture_output=True, text=True, check=False)
    return out.returncode == 0, (out.stdout + out.stderr).strip()


def verdict(samples: list[dict], verified: bool) -> dict:
    first, last = samples[0], samples[-1]
    growth = last["resident_mb"] - first["resident_mb"]
    drop = 1 - last["fps"] / first["fps"]
    return {"memory_growth_mb": growth, "fps_drop": drop, "verified": verified,
            "passed": verified and growth < MAX_GROWTH_MB and drop < MAX_FPS_DROP}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=10.0, help="length of the synthetic video (default 10)")
    p.add_argument("--model", type=Path)
    p.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "rooftop")
    p.add_argument("--backend", default="auto")
    p.add_argument("--record-size", type=int, default=RECORD_SIZE)
    p.add_argument("--jpeg-quality", type=int, default=75)
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    model = args.model or default_model()
    ckpt = load_checkpoint(model)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        video = make_video(args.data, Path(tmp) / "soak_1080p.mp4", args.minutes)
        print(f"video: {args.minutes:g} min of {SIZE[0]}x{SIZE[1]} at {FPS} fps, "
              f"{video.stat().st_size / 1e6:.0f} MB, made in {time.perf_counter() - t0:.0f} s")
        source = Sampler(VideoSource(video), 60.0 if args.minutes >= 6 else 10.0)
        rrd = Path(tmp) / "soak.rrd"
        opts = RunOptions(filter="kalman", out=rrd, backend=args.backend, record_size=args.record_size,
                          jpeg_quality=args.jpeg_quality)
        summary, _ = run(ckpt, source, opts, str(model))
        verified, message = verify(rrd)
        rrd_mb = rrd.stat().st_size / 1e6
    if len(source.samples) < 2:
        print("error: the video is too short to compare two samples", file=sys.stderr)
        return 2
    for s in source.samples:
        print(f"{s['video_s'] / 60:5.2f} min of video: resident {s['resident_mb']:7.1f} MB, {s['fps']:5.1f} fps")
    result = {"model": str(model), "minutes": args.minutes, "backend": args.backend, "record_size": args.record_size,
              "jpeg_quality": args.jpeg_quality, "samples": source.samples, "rrd_mb": rrd_mb,
              "rrd_mb_per_minute": rrd_mb / args.minutes, "latency_ms": summary["latency_ms"],
              "fps": summary["fps"], **verdict(source.samples, verified)}
    print(f".rrd {rrd_mb:.1f} MB ({result['rrd_mb_per_minute']:.1f} MB per minute, --record-size {args.record_size}, "
          f"JPEG quality {args.jpeg_quality}); rerun rrd verify: {'ok' if verified else message}")
    print(f"memory growth {result['memory_growth_mb']:+.1f} MB (limit {MAX_GROWTH_MB:g}), fps change "
          f"{-100 * result['fps_drop']:+.1f} % (limit -{100 * MAX_FPS_DROP:g} %): "
          f"{'PASSED' if result['passed'] else 'FAILED'}")
    print("per stage p50 / p95 ms: " + ", ".join(f"{k} {v['p50']:.1f} / {v['p95']:.1f}"
                                                 for k, v in summary["latency_ms"].items()))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0 if result["passed"] else 1


if __name__ == "__main__":
    from reloc.log import configure

    configure(quiet=True)  # the measurements only, no progress bars
    sys.exit(main())
