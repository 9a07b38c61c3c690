"""Dataset readers behind one entry point: ``open_dataset(path, split)`` detects the layout."""

from __future__ import annotations

from pathlib import Path

from reloc.datasets.base import Dataset, DatasetError, Frame, Intrinsics, MissingSplitError
from reloc.datasets.readers import (
    find_colmap_model,
    read_cambridge,
    read_colmap,
    read_nerfstudio,
    read_sevenscenes,
)

SPLITS = ("train", "test", "all")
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


def open_dataset(path: str | Path, split: str = "train") -> Dataset:
    """The ``split`` ("train", "test" or "all") of the dataset at ``path``, whatever its layout."""
    root = Path(path)
    fmt = detect_format(root)
    if split not in SPLITS:
        raise DatasetError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    return READERS[fmt](root, split)


def parse_dataset_spec(spec: str, default_split: str = "test") -> tuple[Path, str]:
    """``DATASET`` or ``DATASET:split`` -> (path, split)."""
    path, sep, split = spec.rpartition(":")
    if sep and split in SPLITS and path:
        return Path(path), split
    return Path(spec), default_split


__all__ = [
    "READERS",
    "Dataset",
    "DatasetError",
    "Frame",
    "Intrinsics",
    "MissingSplitError",
    "detect_format",
    "open_dataset",
    "parse_dataset_spec",
]
