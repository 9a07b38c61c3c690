"""What the pipeline scripts share: the project root and the model they evaluate by default."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # the scripts run as `python pipelines/NAME.py`, not installed
    sys.path.insert(0, str(ROOT))


def default_model() -> Path:
    """runs/rooftop/model.pt (what pipelines/rooftop.py trains), else the newest runs/*/model.pt."""
    final = ROOT / "runs" / "rooftop" / "model.pt"
    if final.is_file():
        return final
    candidates = sorted((ROOT / "runs").glob("*/model.pt"), key=lambda p: p.stat().st_mtime)
    if not candidates:
        raise SystemExit("error: no runs/*/model.pt; train one (just bench-rooftop) or pass --model")
    return candidates[-1]


def cpu_model() -> str:
    """`lscpu`'s model name: every speed figure names the CPU it was measured on."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
    except OSError:
        return "unknown CPU"
    return next((line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name")),
                "unknown CPU")
