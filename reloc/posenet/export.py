"""Export a checkpoint to one ONNX graph (backbone + heads) for ONNX Runtime or any other ONNX engine
(the library behind ``python -m reloc.export``).

Input ``images`` (N, 3, crop, crop), normalised as the checkpoint's preprocessing says (stored in the graph's
metadata, key ``preprocess``); the batch dimension is dynamic (dense crops run as one batch). Outputs
``position`` (N, 3, scene units), ``quaternion`` (N, 4, unit, w x y z), ``feature`` (N, 2048) and, with an
anchor head, ``anchor_logits`` (N, A). The metadata also holds the checkpoint's sha256, so a cached graph
(``cached_onnx``) is rebuilt when its checkpoint changes.
"""

from __future__ import annotations

import io
import json
import os
import warnings
from pathlib import Path

import torch
from torch import nn

import reloc
from reloc.errors import RelocError, output_error
from reloc.log import logger
from reloc.posenet.checkpoint import file_sha256, load_checkpoint
from reloc.posenet.network import OUTPUTS

FORMAT = "reloc-onnx"
# 2: the "same" padding folded into each Conv (faster in ONNX Runtime, docs/experiments.md); a graph of another version is
# re-exported by cached_onnx like a stale one
GRAPH_VERSION = "2"
OPSET = 17


class ExportError(RelocError):
    """A model that cannot be exported, or an ONNX file that is not this checkpoint's graph."""


class ExportedOutputs(nn.Module):
    """The model's output dict as a tuple of the named outputs it has, in ``OUTPUTS`` order (ONNX outputs are
    positional; anything else the model returns stays out of the graph)."""

    def __init__(self, model: nn.Module, names: list[str]):
        super().__init__()
        self.model = model
        self.names = names

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.model(images)
        return tuple(out[name] for name in self.names)


def output_names(model: nn.Module, crop_size: int) -> list[str]:
    with torch.inference_mode():
        out = model(torch.zeros(2, 3, crop_size, crop_size))
    missing = [name for name in OUTPUTS[:3] if name not in out]
    if missing:
        raise ExportError(f"the model returns no {', '.join(missing)}: not a PoseNet this exporter knows")
    return [name for name in OUTPUTS if name in out]


def export_model(model: nn.Module, crop_size: int, out: str | Path, metadata: dict[str, str]) -> Path:
    """Write ``model`` (in eval mode, float32) as ONNX to ``out``, with ``metadata`` in the graph's
    metadata_props. The TorchScript exporter (``dynamo=False``) needs no onnxscript and gives outputs equal to
    eager torch to float rounding."""
    import onnx

    model = model.eval().float()
    names = output_names(model, crop_size)
    wrapper = ExportedOutputs(model, names).eval()
    buffer = io.BytesIO()
    try:
        with warnings.catch_warnings():
            # the tracer's notes on shapes: the padding of each convolution is fixed for the crop size, which
            # the graph's input fixes too; only the batch dimension varies
            warnings.simplefilter("ignore")
            torch.onnx.export(wrapper, (torch.zeros(1, 3, crop_size, crop_size),), buffer, dynamo=False,
                              input_names=["images"], output_names=names, opset_version=OPSET,
                              dynamic_axes={name: {0: "batch"} for name in ["images", *names]})
    except Exception as e:  # any exporter failure is one clear message
        raise ExportError(f"cannot export this model to ONNX: {type(e).__name__}: {str(e).splitlines()[0]}") from e
    graph = onnx.load_from_string(buffer.getvalue())
    for key, value in {"format": FORMAT, "graph_version": GRAPH_VERSION, **metadata}.items():
        graph.metadata_props.add(key=key, value=value)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".partial")  # renamed into place: a reader never sees half a graph
    try:
        partial.write_bytes(graph.SerializeToString())
        os.replace(partial, out)
    except OSError as e:
        partial.unlink(missing_ok=True)
        raise output_error(out, e) from e
    return out


def checkpoint_metadata(checkpoint: str | Path, ckpt) -> dict[str, str]:
    return {"checkpoint_sha256": file_sha256(checkpoint), "checkpoint": Path(checkpoint).name,
            "code_version": reloc.__version__, "backbone": ckpt.model.config.backbone,
            "preprocess": json.dumps(ckpt.preprocess.to_dict()),
            "mean_image": "yes" if ckpt.mean_image is not None else "no"}


def export_checkpoint(checkpoint: str | Path, out: str | Path | None = None, ckpt=None) -> Path:
    """Export the checkpoint file (already loaded as ``ckpt``, or loaded here) to ``out`` (default: beside it,
    ``.onnx``)."""
    checkpoint = Path(checkpoint)
    ckpt = ckpt or load_checkpoint(checkpoint)
    out = Path(out) if out else checkpoint.with_suffix(".onnx")
    return export_model(ckpt.model, ckpt.preprocess.crop_size, out, checkpoint_metadata(checkpoint, ckpt))


def read_metadata(path: str | Path) -> dict[str, str]:
    """The graph's metadata_props, read without the weights' tensors."""
    import onnx

    graph = onnx.load(str(path), load_external_data=False)
    return {p.key: p.value for p in graph.metadata_props}


def onnx_matches(path: Path, sha256: str) -> bool:
    """Whether ``path`` is a reloc ONNX graph exported from the checkpoint with this hash."""
    try:
        meta = read_metadata(path)
    except Exception:  # noqa: BLE001  (unreadable, truncated, not ONNX: not a match)
        return False
    return (meta.get("format") == FORMAT and meta.get("graph_version") == GRAPH_VERSION
            and meta.get("checkpoint_sha256") == sha256)


def cached_onnx(checkpoint: str | Path, ckpt=None) -> Path:
    """``model.onnx`` beside ``model.pt``, exported on first use; a graph of another checkpoint (stale or
    foreign: its stored hash differs) is replaced, so a changed checkpoint never runs an old graph."""
    checkpoint = Path(checkpoint)
    path = checkpoint.with_suffix(".onnx")
    if path.exists() and onnx_matches(path, file_sha256(checkpoint)):
        return path
    why = "is not this checkpoint's graph of this reloc version" if path.exists() else "does not exist yet"
    logger(__name__).info(f"exporting {checkpoint} to {path} ({path.name} {why})")
    return export_checkpoint(checkpoint, path, ckpt)


