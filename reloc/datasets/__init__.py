"""Dataset readers behind one entry point: ``open_dataset(path, split)`` detects the layout.

Splits: a dataset lists its ``train`` and ``test`` frames; reloc holds out whole blocks of consecutive
training frames as ``val`` (every VALIDATION_EVERY-th block of VALIDATION_BLOCK), so that every choice is
made on frames the model and the map never saw and the test split is only reported. ``train`` is what is
left for learning, ``trainval`` the dataset's whole training listing (for a final model), ``all`` every
frame.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from reloc.datasets.base import Dataset, DatasetError, Frame, Intrinsics, MissingSplitError
from reloc.datasets.readers import (
    find_colmap_model,
    read_cambridge,
    read_colmap,
    read_nerfstudio,
    read_sevenscenes,
)

SPLITS = ("train", "val", "trainval", "test", "all")
# Blocks of 10 frames, every 5th held out: gaps between training stretches, as rooftop's test blocks are
# (every 4th of 10), so validation asks the same question as the test (interpolate along the path).
VALIDATION_BLOCK, VALIDATION_EVERY = 10, 5
READERS = {
    "nerfstudio": read_nerfstudio,
    "cambridge": read_cambridge,
    "7scenes": read_sevenscenes,
    "colmap": read_colmap,
}


def detect_format(root: Path) -> str:
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"dataset folder not found: {root}")
    if (root / "transforms.json").is_file():
        return "nerfstudio"
    if (root / "dataset_train.txt").is_file() or (root / "dataset_test.txt").is_file():
        return "cambridge"
    if (root / "TrainSplit.txt").is_file() or (root / "TestSplit.txt").is_file():
        return "7scenes"
    if find_colmap_model(root) is not None:
        return "colmap"
    raise DatasetError(
        f"{root}: unknown dataset layout; expected transforms.json (nerfstudio), dataset_train.txt "
        "(Cambridge Landmarks), TrainSplit.txt (7-Scenes) or a COLMAP model (sparse/cameras.bin|txt)"
    )


def validation_blocks(n_frames: int) -> list[bool]:
    """For each of ``n_frames`` training frames in capture order: does it belong to the validation split?
    Fewer than VALIDATION_EVERY blocks give no validation frames (the frames are too few to spare)."""
    return [(i // VALIDATION_BLOCK) % VALIDATION_EVERY == VALIDATION_EVERY - 1 for i in range(n_frames)]


def open_dataset(path: str | Path, split: str = "train") -> Dataset:
    """The ``split`` (one of SPLITS) of the dataset at ``path``, whatever its layout."""
    root = Path(path)
    fmt = detect_format(root)
    if split not in SPLITS:
        raise DatasetError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    if split in ("test", "all"):
        return READERS[fmt](root, split)
    listed = READERS[fmt](root, "train")
    if split == "trainval":
        return replace(listed, split=split)
    held_out = validation_blocks(len(listed.frames))
    if split == "val" and not any(held_out):
        raise MissingSplitError(f"{root}: {len(listed.frames)} training frames are too few to hold out a "
                                f"validation split (blocks of {VALIDATION_BLOCK}, every {VALIDATION_EVERY}th)")
    frames = [f for f, v in zip(listed.frames, held_out) if v == (split == "val")]
    return replace(listed, split=split, frames=frames)


def parse_dataset_spec(spec: str, default_split: str = "test") -> tuple[Path, str]:
    """``DATASET`` or ``DATASET:split`` -> (path, split)."""
    path, sep, split = spec.rpartition(":")
    if sep and split in SPLITS and path:
        return Path(path), split
    return Path(spec), default_split


__all__ = [
    "READERS",
    "SPLITS",
    "Dataset",
    "DatasetError",
    "Frame",
    "Intrinsics",
    "MissingSplitError",
    "detect_format",
    "open_dataset",
    "parse_dataset_spec",
    "validation_blocks",
]
