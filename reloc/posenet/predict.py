"""Image(s) -> Prediction with a trained model: the one inference path used by evaluate, train's validation,
the robustness evaluation and the streaming pipeline, whatever runs the network (eager torch or ONNX Runtime).

A backend maps a normalised batch (N, 3, crop, crop) to the named outputs ``position``, ``quaternion``,
``feature`` and (anchor head) ``anchor_logits``, as float32 numpy arrays; everything after that (dense crop
voting, confidence) is computed here from those outputs alone, so both backends give the same poses.
"""

from __future__ import annotations

import importlib.util
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from reloc.errors import ConfigError, OutputError
from reloc.geometry import Pose, average_quaternions
from reloc.log import logger
from reloc.posenet.device import autocast, resolve_device
from reloc.posenet.network import OUTPUTS
from reloc.posenet.preprocess import Preprocessor

BACKENDS = ("auto", "onnxruntime", "torch")
BACKEND_HELP = ("what runs the model: onnxruntime (MODEL exported to .onnx beside it on first use, re-exported "
                "when MODEL changes), torch, or auto (default: onnxruntime if installed and no --bf16)")


@dataclass
class Prediction:
    pose: Pose
    feature: np.ndarray  # the 2048-d localization feature (mean over crops)
    confidence: float | None = None  # anchor head: the top anchor's softmax probability; affine head: None
    timings: dict[str, float] = field(default_factory=dict)  # ms of the call that made it: preprocess, model


def softmax(logits: np.ndarray) -> np.ndarray:
    e = np.exp(logits - logits.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def dense_position(out: dict[str, np.ndarray]) -> np.ndarray:
    """The position from many crops: their mean, or with an anchor head the anchor the crops vote for (mean
    softmax), as the crops that picked it place it; averaging crops that picked different anchors would land
    between places. Should no crop pick the voted anchor, the crop most confident in it decides."""
    if "anchor_logits" not in out:
        return out["position"].mean(0)
    probs = softmax(out["anchor_logits"])
    best = int(probs.mean(0).argmax())
    voters = probs.argmax(1) == best
    if not voters.any():
        voters = np.arange(len(probs)) == probs[:, best].argmax()
    return out["position"][voters].mean(0)


# ----------------------------------------------------------------------------- backends
class TorchBackend:
    name = "torch"

    def __init__(self, model: torch.nn.Module, bf16: bool = False):
        """Runs ``model`` where its weights are (CPU or GPU); batches and outputs stay on the CPU."""
        self.model = model.eval()
        self.bf16 = bf16
        self.device = next(model.parameters(), torch.empty(0)).device  # a module without weights: the CPU

    @torch.inference_mode()
    def __call__(self, batch: torch.Tensor) -> dict[str, np.ndarray]:
        with autocast(self.device, "bf16" if self.bf16 else "fp32"):
            out = self.model(batch.to(self.device, non_blocking=True))
        return {k: out[k].float().cpu().numpy() for k in OUTPUTS if k in out}


def onnxruntime_installed() -> bool:
    return importlib.util.find_spec("onnxruntime") is not None


class OnnxRuntimeBackend:
    name = "onnxruntime"

    def __init__(self, path: str | Path, threads: int = 1):
        """``threads``: intra-op threads of the one session (inter-op parallelism off: the graph is a chain)."""
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self.output_names = [o.name for o in self.session.get_outputs()]

    def __call__(self, batch: torch.Tensor | np.ndarray) -> dict[str, np.ndarray]:
        x = np.ascontiguousarray(batch.numpy() if isinstance(batch, torch.Tensor) else batch, dtype=np.float32)
        return dict(zip(self.output_names, self.session.run(self.output_names, {"images": x})))


def resolve_backend(backend: str, bf16: bool = False) -> str:
    """``auto``: ONNX Runtime when it is installed, torch when it is not or bf16 autocast (a torch feature)
    is asked for."""
    if backend not in BACKENDS:
        raise ConfigError(f"unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    if backend == "auto":
        return "onnxruntime" if onnxruntime_installed() and not bf16 else "torch"
    if backend == "onnxruntime" and not onnxruntime_installed():
        raise ConfigError("--backend onnxruntime: onnxruntime is not installed (pip install onnxruntime)")
    return backend


# ----------------------------------------------------------------------------- predictor
class Predictor:
    def __init__(self, model: torch.nn.Module | TorchBackend | OnnxRuntimeBackend, preprocessor: Preprocessor,
                 bf16: bool = False):
        """``model``: a PoseNet (run by eager torch, bf16 autocast if asked) or a backend."""
        self.backend = TorchBackend(model, bf16) if isinstance(model, torch.nn.Module) else model
        self.preprocessor = preprocessor

    @classmethod
    def from_checkpoint(cls, ckpt, bf16: bool = False, backend: str = "torch", path: str | Path | None = None,
                        threads: int | None = None, device: str = "cpu") -> Predictor:
        """``backend`` onnxruntime (or auto, where it is installed) runs the graph exported beside the
        checkpoint file ``path`` (exported on first use, rebuilt when the checkpoint changes) on ``threads``
        intra-op threads (default: torch's thread count). ``device`` a GPU (reloc.posenet.device): torch
        runs the model there (ONNX Runtime runs on the CPU here)."""
        where = resolve_device(device)
        if where.type == "cuda":
            if backend == "onnxruntime":
                raise ConfigError(f"--backend onnxruntime runs on the CPU: with --device {device} use --backend "
                                  "torch (or auto)")
            return cls(ckpt.model.to(where), ckpt.preprocessor(), bf16)
        if resolve_backend(backend, bf16) == "torch" or (backend == "auto" and path is None):
            return cls(ckpt.model, ckpt.preprocessor(), bf16)
        if path is None:
            raise ConfigError("the onnxruntime backend needs the checkpoint's file (to export it beside)")
        from reloc.posenet.export import ExportError, cached_onnx

        try:
            graph = cached_onnx(path, ckpt)
        except (OSError, OutputError, ExportError) as e:  # e.g. a read-only model folder: auto runs on torch
            if backend != "auto":
                raise
            logger(__name__).warning(f"running the model with torch: no ONNX graph ({e})")
            return cls(ckpt.model, ckpt.preprocessor(), bf16)
        return cls(OnnxRuntimeBackend(graph, threads or torch.get_num_threads()), ckpt.preprocessor())

    @property
    def backend_name(self) -> str:
        return self.backend.name

    def preprocess(self, image: np.ndarray) -> torch.Tensor:
        """One image's centre crop, normalised: (1, 3, crop, crop)."""
        return self.preprocessor.center(image)

    def infer(self, batch: torch.Tensor) -> dict[str, np.ndarray]:
        """The backend's named outputs for a normalised batch."""
        return self.backend(batch)

    def warm_up(self) -> None:
        """One untimed pass: the first call allocates and picks kernels (far slower than the next ones)."""
        c = self.preprocessor.config.crop_size
        self.infer(torch.zeros(1, 3, c, c))

    def _timed_infer(self, make_batch) -> tuple[dict[str, np.ndarray], dict[str, float]]:
        """The outputs for the batch ``make_batch()`` builds, and the ms of both steps."""
        t0 = time.perf_counter()
        batch = make_batch()
        t1 = time.perf_counter()
        out = self.infer(batch)
        return out, {"preprocess": 1000 * (t1 - t0), "model": 1000 * (time.perf_counter() - t1)}

    def predict_center(self, images: list[np.ndarray]) -> list[Prediction]:
        """One centre crop per image, all images in one batch (the timings are the batch's); confidence = the
        top anchor's probability (None without anchors)."""
        out, timings = self._timed_infer(lambda: torch.cat([self.preprocess(img) for img in images]))
        conf = None if "anchor_logits" not in out else softmax(out["anchor_logits"]).max(1)
        return [Prediction(Pose(p, q), f, None if conf is None else float(conf[i]), timings)
                for i, (p, q, f) in enumerate(zip(out["position"], out["quaternion"], out["feature"]))]

    def predict_dense(self, image: np.ndarray, n_crops: int = 128) -> Prediction:
        """Pose from ~n_crops uniformly spaced crops in one batch: the voted anchor (or mean position) and the
        sign-invariant mean quaternion; confidence = the voted anchor's mean probability."""
        out, timings = self._timed_infer(lambda: self.preprocessor.dense(image, n_crops))
        conf = None if "anchor_logits" not in out else float(softmax(out["anchor_logits"]).mean(0).max())
        pose = Pose(dense_position(out), average_quaternions(out["quaternion"]))
        return Prediction(pose, out["feature"].mean(0), conf, timings)

    def predict(self, images: list[np.ndarray], crops: str = "center", n_crops: int = 128) -> list[Prediction]:
        if crops == "center":
            return self.predict_center(images)
        if crops == "dense":
            return [self.predict_dense(img, n_crops) for img in images]
        raise ConfigError(f"unknown crop mode {crops!r}; expected 'center' or 'dense'")
