"""Image(s) -> Pose with a trained model: the one inference path used by evaluate, train's
validation and the streaming pipeline."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np
import torch

from reloc.geometry import Pose, average_quaternions
from reloc.model import PoseNet
from reloc.preprocess import Preprocessor


@dataclass
class Prediction:
    pose: Pose
    feature: np.ndarray  # the 2048-d localization feature (mean over crops)


def autocast(enabled: bool):
    """bf16 autocast on the CPU (AMX makes it faster on recent Xeons), or nothing."""
    return torch.autocast("cpu", dtype=torch.bfloat16) if enabled else contextlib.nullcontext()


class Predictor:
    def __init__(self, model: PoseNet, preprocessor: Preprocessor, bf16: bool = False):
        self.model = model.eval()
        self.preprocessor = preprocessor
        self.bf16 = bf16

    @torch.inference_mode()
    def forward(self, batch: torch.Tensor) -> dict[str, np.ndarray]:
        with autocast(self.bf16):
            out = self.model(batch)
        return {k: out[k].float().numpy() for k in ("position", "quaternion", "feature")}

    def predict_center(self, images: list[np.ndarray]) -> list[Prediction]:
        """One centre crop per image, all images in one batch."""
        batch = torch.cat([self.preprocessor.center(img) for img in images])
        out = self.forward(batch)
        return [Prediction(Pose(p, q), f) for p, q, f in zip(out["position"], out["quaternion"], out["feature"])]

    def predict_dense(self, image: np.ndarray, n_crops: int = 128) -> Prediction:
        """Average of the poses of ~n_crops uniformly spaced crops (quaternions averaged sign-invariantly)."""
        out = self.forward(self.preprocessor.dense(image, n_crops))
        pose = Pose(out["position"].mean(0), average_quaternions(out["quaternion"]))
        return Prediction(pose, out["feature"].mean(0))

    def predict(self, images: list[np.ndarray], crops: str = "center", n_crops: int = 128) -> list[Prediction]:
        if crops == "center":
            return self.predict_center(images)
        if crops == "dense":
            return [self.predict_dense(img, n_crops) for img in images]
        raise ValueError(f"unknown crop mode {crops!r}; expected 'center' or 'dense'")
