"""Checkpoints: the model's state dict plus everything needed to use it alone, written atomically
and read back with ``weights_only=True`` (no pickled code runs on load). The network's shape is the
``ModelConfig`` in ``meta["model"]``; other format versions are rejected (retrain)."""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

import reloc
from reloc.datasets import Intrinsics
from reloc.errors import RelocError, disk_nearly_full, output_error
from reloc.posenet.network import ModelConfig, PoseNet
from reloc.posenet.preprocess import PreprocessConfig, Preprocessor

FORMAT = "reloc-posenet"
FORMAT_VERSION = 2  # 2: meta["model"] = ModelConfig (one position head, anchors in scene units)


class CheckpointError(RelocError):
    """A file that is missing, unreadable, or not a reloc checkpoint."""


@dataclass
class Checkpoint:
    model: PoseNet
    preprocess: PreprocessConfig
    meta: dict = field(default_factory=dict)  # beta, units, dataset, epoch, train timing; "model" is written on save
    train_positions: np.ndarray | None = None  # training camera centres, for context in recordings
    train_quaternions: np.ndarray | None = None
    intrinsics: Intrinsics | None = None
    mean_image: np.ndarray | None = None
    train_features: np.ndarray | None = None  # 2048-d features of the training images (NN baseline)

    def preprocessor(self) -> Preprocessor:
        return Preprocessor(self.preprocess, self.mean_image)

    @property
    def train_split(self) -> str:
        """The dataset split the model learned from (checkpoints older than the val split: all of train)."""
        return self.meta.get("train_split", "trainval")


def _tensor(a, dtype=None):
    return None if a is None else torch.as_tensor(np.asarray(a, dtype=dtype))


def _array(t):
    return None if t is None else t.numpy()


def file_sha256(path: str | Path) -> str:
    """The identity of a checkpoint file: the ONNX graph and the map beside a model are keyed by it."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def save_checkpoint(ckpt: Checkpoint, path: str | Path, extra: dict | None = None) -> Path:
    """Write atomically (temp file + rename) so an interrupted save never leaves a broken model.pt."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "code_version": reloc.__version__,
        "state_dict": ckpt.model.state_dict(),
        "preprocess": ckpt.preprocess.to_dict(),
        "meta": {**ckpt.meta, "model": asdict(ckpt.model.config)},
        "train_positions": _tensor(ckpt.train_positions),
        "train_quaternions": _tensor(ckpt.train_quaternions),
        "intrinsics": None if ckpt.intrinsics is None else ckpt.intrinsics.to_dict(),
        "mean_image": _tensor(ckpt.mean_image, np.float16),
        "train_features": _tensor(ckpt.train_features, np.float16),
        "extra": extra or {},
    }
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    except OSError as e:
        raise output_error(path, e) from e
    except RuntimeError as e:  # torch.save reports a full disk as a RuntimeError; anything else is a bug
        if not disk_nearly_full(path):
            raise
        raise output_error(path, e) from e
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def read_payload(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise CheckpointError(f"{path} is not a reloc checkpoint (cannot be read as one: "
                              f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a reloc checkpoint (no '{FORMAT}' format tag); "
                              "train one with python -m reloc.train")
    version = payload.get("format_version", 0)
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{path} is a format-{version} reloc checkpoint; this reloc reads format "
                              f"{FORMAT_VERSION} only: retrain it with python -m reloc.train")
    return payload


def load_checkpoint(path: str | Path) -> Checkpoint:
    payload = read_payload(path)
    config = ModelConfig(**payload["meta"]["model"])
    model = PoseNet(config, pretrained=False)
    try:
        model.load_state_dict(payload["state_dict"], strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{path}: weights do not match the model {config}: {str(e).splitlines()[0]}") from None
    model.eval()
    intr = payload.get("intrinsics")
    mean = payload.get("mean_image")
    feats = payload.get("train_features")
    return Checkpoint(
        model=model,
        preprocess=PreprocessConfig.from_dict(payload["preprocess"]),
        meta=payload["meta"],
        train_positions=_array(payload.get("train_positions")),
        train_quaternions=_array(payload.get("train_quaternions")),
        intrinsics=None if intr is None else Intrinsics.from_dict(intr),
        mean_image=None if mean is None else mean.float().numpy(),
        train_features=None if feats is None else feats.float().numpy(),
    )
