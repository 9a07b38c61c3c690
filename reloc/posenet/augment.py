"""Training augmentation: synthetic camera turns (exact homographies), random crops, photometric
jitter and appearance changes (blur, exposure, colour cast, noise, compression), each batch labelled with
the pose of the camera that would have seen it. Flips or free
rotations of the image are not used: they change the pose in ways a label cannot follow."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from reloc.datasets import Dataset, Intrinsics
from reloc.geometry import quat_multiply, quat_to_rotmat, random_view_rotation
from reloc.posenet.preprocess import Preprocessor, load_rgb

ASSUMED_HFOV_DEG = 60.0  # for datasets without intrinsics (e.g. Cambridge Landmarks' text files)


def photometric_jitter(crop: np.ndarray, strength: float, rng: np.random.Generator) -> np.ndarray:
    """Random saturation, contrast and brightness, each scaled by up to ``strength`` either way."""
    if strength <= 0:
        return crop
    x = crop.astype(np.float32)
    gray = x.mean(axis=2, keepdims=True)
    x = gray + (x - gray) * rng.uniform(1 - strength, 1 + strength)  # saturation
    x = x.mean() + (x - x.mean()) * rng.uniform(1 - strength, 1 + strength)  # contrast
    x = x * rng.uniform(1 - strength, 1 + strength)  # brightness
    return np.clip(x, 0, 255).astype(np.uint8)


def appearance(crop: np.ndarray, probability: float, rng: np.random.Generator) -> np.ndarray:
    """What a camera does to a view it revisits: each of blur (defocus or motion), exposure, colour cast,
    sensor noise and JPEG compression applied with ``probability``, at random strengths. PoseNet is the
    stream's answer where matching fails (blur, dark frames), so it should not fail there as well. The
    ranges are the camera's, not the robustness benchmark's corruption levels (reloc.robust)."""
    if probability <= 0:
        return crop
    x = crop
    if rng.random() < probability:  # blur: half defocus (Gaussian), half linear motion
        if rng.random() < 0.5:
            x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.5, 2.5))
        else:
            length = int(rng.integers(3, 12))
            kernel = np.zeros((length, length), np.float32)
            kernel[length // 2] = 1.0 / length
            turn = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), rng.uniform(0, 180), 1.0)
            kernel = cv2.warpAffine(kernel, turn, (length, length))
            x = cv2.filter2D(x, -1, kernel / max(kernel.sum(), 1e-6))
    f = x.astype(np.float32) / 255
    if rng.random() < probability:  # exposure: a gamma and a gain, from dim to bright
        f = rng.uniform(0.5, 1.3) * f ** rng.uniform(0.7, 1.8)
    if rng.random() < probability:  # colour cast (white balance)
        f = f * rng.uniform(0.8, 1.2, size=3).astype(np.float32)
    if rng.random() < probability:  # sensor noise
        f = f + rng.normal(0, rng.uniform(0.01, 0.05), size=f.shape).astype(np.float32)
    x = (np.clip(f, 0, 1) * 255 + 0.5).astype(np.uint8)
    if rng.random() < probability:
        _, buf = cv2.imencode(".jpg", x, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(15, 80))])
        x = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    return x


def rotate_view(rgb: np.ndarray, R_orig_virtual: np.ndarray, fx: float, fy: float, cx: float, cy: float,
                fill: int = 127) -> np.ndarray:
    """The image the same camera would have taken after turning by ``R_orig_virtual`` (about its centre).

    A pure rotation needs no depth: virtual pixel u' sees the ray R K^-1 u' of the original camera, so
    the view is exact wherever the original image covers it; the rest is filled with mid grey (zero
    after normalisation)."""
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    H = K @ np.asarray(R_orig_virtual, dtype=np.float64) @ np.linalg.inv(K)  # virtual pixel -> original pixel
    h, w = rgb.shape[:2]
    return cv2.warpPerspective(rgb, H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=(fill, fill, fill))


@dataclass(frozen=True)
class ViewRotation:
    """Synthetic turns of the training cameras: each training image is re-rendered as seen by the same
    camera turned by a random rotation (exact for any scene, see rotate_view) and labelled with that
    rotated orientation. Test views of a walk often look in directions no training frame looked in at
    that place; this shows the network such views, and that turning does not move it."""

    max_deg: float
    fx: float  # intrinsics of the resized training images
    fy: float
    cx: float
    cy: float

    @classmethod
    def for_dataset(cls, dataset: Dataset, resized_shape: tuple[int, ...], max_deg: float) -> ViewRotation | None:
        """Turns of up to ``max_deg`` for images of ``dataset`` resized to ``resized_shape``; None if 0.
        A dataset without intrinsics gets a pinhole with a 60 degree field of view."""
        if max_deg <= 0:
            return None
        k = dataset.intrinsics
        if k is None:
            h, w = load_rgb(dataset.frames[0].image_path).shape[:2]
            f = 0.5 * w / np.tan(np.radians(ASSUMED_HFOV_DEG) / 2)
            k = Intrinsics(f, f, w / 2, h / 2, w, h)
        k = k.scaled_to(resized_shape[1], resized_shape[0])
        return cls(max_deg, k.fx, k.fy, k.cx, k.cy)

    def apply(self, img: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(turned image, the turn as a quaternion R_orig_virtual)."""
        q = random_view_rotation(self.max_deg, rng)
        return rotate_view(img, quat_to_rotmat(q), self.fx, self.fy, self.cx, self.cy), q


def augmented_batch(images: list[np.ndarray], positions: np.ndarray, quaternions: np.ndarray, idx,
                    rng: np.random.Generator, preprocessor: Preprocessor, jitter: float = 0.0,
                    view_rotation: ViewRotation | None = None, appearance_probability: float = 0.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One training batch of the resized ``images`` at ``idx``: (normalised random crops, positions,
    quaternions), the orientation labels turned with the view when ``view_rotation`` is set."""
    c = preprocessor.config.crop_size
    crops, quats = [], []
    for i in idx:
        img, q = images[i], quaternions[i]
        if view_rotation is not None:
            img, turn = view_rotation.apply(img, rng)
            q = quat_multiply(q, turn)
        y, x = int(rng.integers(0, img.shape[0] - c + 1)), int(rng.integers(0, img.shape[1] - c + 1))
        crop = photometric_jitter(img[y:y + c, x:x + c], jitter, rng)
        crop = appearance(crop, appearance_probability, rng)
        crops.append(preprocessor.normalize(crop[None], img.shape, [(y, x)]))
        quats.append(q)
    pos = torch.tensor(np.asarray(positions)[np.asarray(idx)], dtype=torch.float32)
    return torch.cat(crops), pos, torch.tensor(np.stack(quats), dtype=torch.float32)
