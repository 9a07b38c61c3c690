"""One picture of every corruption at every level: rows are corruptions, columns clean then 1-5."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from reloc.errors import output_error
from reloc.robust.corruptions import CORRUPTIONS, SEVERITIES, corrupt, frame_rng

LABEL_HEIGHT = 22
LABEL_WIDTH = 110


def _label(text: str, width: int, height: int) -> np.ndarray:
    tile = np.full((height, width, 3), 255, np.uint8)
    cv2.putText(tile, text, (6, height // 2 + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return tile


def corruption_grid(
    image: np.ndarray, names: list[str] | None = None, seed: int = 0, tile_width: int = 240
) -> np.ndarray:
    """RGB uint8 grid; every tile is corrupted at full resolution, then shrunk to ``tile_width``."""
    names = names or list(CORRUPTIONS)
    h, w = image.shape[:2]
    tile_height = round(h * tile_width / w)

    def shrink(img: np.ndarray) -> np.ndarray:
        return cv2.resize(img, (tile_width, tile_height), interpolation=cv2.INTER_AREA)

    header = [_label("", LABEL_WIDTH, LABEL_HEIGHT), _label("clean", tile_width, LABEL_HEIGHT)]
    header += [_label(f"severity {s}", tile_width, LABEL_HEIGHT) for s in SEVERITIES]
    rows = [np.hstack(header)]
    for name in names:
        tiles = [_label(name, LABEL_WIDTH, tile_height), shrink(image)]
        tiles += [shrink(corrupt(name, image, s, frame_rng(seed, name, s, 0))[0]) for s in SEVERITIES]
        rows.append(np.hstack(tiles))
    return np.vstack(rows)


def save_grid(image: np.ndarray, path: str | Path, names: list[str] | None = None, seed: int = 0) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    grid = corruption_grid(image, names, seed)
    if not cv2.imwrite(str(path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR)):
        raise output_error(path, RuntimeError("cv2.imwrite failed"))
    return path
