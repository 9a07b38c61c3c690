"""Reading a recording back: what a test of a .rrd file checks."""

import subprocess
from collections import defaultdict
from pathlib import Path

import rerun as rr

RERUN = Path(__file__).resolve().parents[1] / ".venv" / "bin" / "rerun"


def read_back(path: Path) -> dict[str, list[int]]:
    """Entity path -> the 'frame' timeline values of its rows (static rows as -1), read with rerun's chunk API."""
    frames: dict[str, list[int]] = defaultdict(list)
    for chunk in rr.chunk.RrdReader(path).stream():
        if "frame" in chunk.timeline_names:
            frames[chunk.entity_path].extend(chunk.to_record_batch().column("frame").to_pylist())
        else:
            frames[chunk.entity_path].extend([-1] * chunk.num_rows)
    return frames


def verify(path: Path) -> None:
    out = subprocess.run([str(RERUN), "rrd", "verify", str(path)], capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stdout + out.stderr
