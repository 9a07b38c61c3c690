"""Image(s) -> Pose with a trained model: the one inference path used by evaluate, train's
validation and the streaming pipeline."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np
import torch

from reloc.datasets import Intrinsics
from reloc.geometry import Pose, average_quaternions, crop_camera_rotation, quat_conjugate, quat_multiply
from reloc.model import PoseNet
from reloc.preprocess import Preprocessor, crop_centre_shift, dense_offsets, focal_in_resized


@dataclass
class Prediction:
    pose: Pose
    feature: np.ndarray  # the 2048-d localization feature (mean over crops)


def native_bf16() -> bool:
    """Whether this CPU computes bfloat16 natively (AMX tiles or AVX512-BF16); elsewhere torch emulates
    it and bf16 autocast is slower than float32."""
    probes = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")  # private: absent in some torch releases
    return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in probes)


def autocast(enabled: bool):
    """bf16 autocast on the CPU (AMX makes it faster on recent Xeons), or nothing."""
    return torch.autocast("cpu", dtype=torch.bfloat16) if enabled else contextlib.nullcontext()


def dense_position(out: dict[str, np.ndarray]) -> np.ndarray:
    """The position from many crops: their mean, or with an anchor head the anchor the crops vote for
    (mean softmax), refined by the mean of its offsets if it has them; averaging crops that picked different anchors
    would land between places."""
    if "anchor_logits" not in out:
        return out["position"].mean(0)
    logits = out["anchor_logits"] - out["anchor_logits"].max(1, keepdims=True)
    probs = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    best = int(probs.mean(0).argmax())
    return out["anchor_positions"][best]


class Predictor:
    def __init__(self, model: PoseNet, preprocessor: Preprocessor, bf16: bool = False,
                 crop_intrinsics: Intrinsics | None = None):
        """``crop_intrinsics``: set for models trained with rotation-consistent crops; a dense crop then
        predicts the virtual camera looking through it, which is rotated back before averaging."""
        self.model = model.eval()
        self.preprocessor = preprocessor
        self.bf16 = bf16
        self.crop_intrinsics = crop_intrinsics

    @classmethod
    def from_checkpoint(cls, ckpt, bf16: bool = False) -> Predictor:
        rotate = ckpt.meta.get("config", {}).get("crop_rotation", False)
        return cls(ckpt.model, ckpt.preprocessor(), bf16, ckpt.intrinsics if rotate else None)

    @torch.inference_mode()
    def forward(self, batch: torch.Tensor) -> dict[str, np.ndarray]:
        with autocast(self.bf16):
            out = self.model(batch)
        keys = ("position", "quaternion", "feature", "anchor_logits")
        return {k: out[k].float().numpy() for k in keys if k in out} | (
            {} if self.model.anchors is None else {"anchor_positions": self.model.anchors.numpy()})

    def predict_center(self, images: list[np.ndarray]) -> list[Prediction]:
        """One centre crop per image, all images in one batch."""
        batch = torch.cat([self.preprocessor.center(img) for img in images])
        out = self.forward(batch)
        return [Prediction(Pose(p, q), f) for p, q, f in zip(out["position"], out["quaternion"], out["feature"])]

    def predict_dense(self, image: np.ndarray, n_crops: int = 128) -> Prediction:
        """Average of the poses of ~n_crops uniformly spaced crops (quaternions averaged sign-invariantly)."""
        resized = self.preprocessor.resize(image)
        c = self.preprocessor.config.crop_size
        offsets = dense_offsets(resized.shape, c, n_crops)
        out = self.forward(self.preprocessor.crops_to_tensor(resized, offsets))
        quats = out["quaternion"]
        if self.crop_intrinsics is not None:
            k = self.crop_intrinsics
            fx, fy = focal_in_resized(k.fx, k.fy, k.width, k.height, resized.shape)
            quats = np.stack([quat_multiply(q, quat_conjugate(crop_camera_rotation(*crop_centre_shift(o, resized.shape, c),
                                                                                   fx, fy)))
                              for q, o in zip(quats, offsets)])
        pose = Pose(dense_position(out), average_quaternions(quats))
        return Prediction(pose, out["feature"].mean(0))

    def predict(self, images: list[np.ndarray], crops: str = "center", n_crops: int = 128) -> list[Prediction]:
        if crops == "center":
            return self.predict_center(images)
        if crops == "dense":
            return [self.predict_dense(img, n_crops) for img in images]
        raise ValueError(f"unknown crop mode {crops!r}; expected 'center' or 'dense'")
