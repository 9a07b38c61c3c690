"""The single place that turns an image into a network input; shared by train, evaluate and run.

Resize (by default squashed to 184x184), take crops of 160 (random in training, the centre or a dense
grid at test), subtract a mean (per channel, or a per-scene mean image), divide by the std. The paper
rescales the short side to 256 and crops 224 (``PreprocessConfig(256, 224, squash=False)``); the smaller
input halves the cost of a training step (see docs/experiments.md).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from reloc.errors import RelocError


class ImageReadError(RelocError):
    """An image file that is missing or cannot be decoded."""


@dataclass(frozen=True)
class PreprocessConfig:
    short_side: int = 184
    crop_size: int = 160
    mean: tuple[float, float, float] = (0.5, 0.5, 0.5)  # EfficientNet-Lite0 ImageNet normalisation
    std: tuple[float, float, float] = (0.5, 0.5, 0.5)
    # squash: resize to short_side x short_side ignoring the aspect ratio, so a crop keeps the whole
    # field of view (a centre crop of a 16:9 frame throws half of it away); paper: False.
    squash: bool = True

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> PreprocessConfig:
        return cls(int(d["short_side"]), int(d["crop_size"]), tuple(d["mean"]), tuple(d["std"]), bool(d["squash"]))


def load_rgb(path: str | Path) -> np.ndarray:
    """Read an image file as RGB uint8 (H, W, 3)."""
    path = Path(path)
    if not path.is_file():
        raise ImageReadError(f"image not found: {path}")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ImageReadError(f"cannot decode image: {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def shrink(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``image`` resized to ``size`` (w, h) with the area filter. While the shrink is 4x or more, the image
    is first halved (the area filter's fast path in OpenCV: 0.8 ms for a 1920x1080 frame, where a direct
    shrink to 184x184 takes 13 ms on an AMD EPYC core): on a rooftop frame upscaled to 1920x1080, 0.3 grey
    levels from the direct resize on average."""
    h, w = image.shape[:2]
    if (w, h) == tuple(size):
        return image
    while min(w / size[0], h / size[1]) >= 4:
        image = cv2.resize(image, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        h, w = image.shape[:2]
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def dense_offsets(shape: tuple[int, ...], crop: int, n: int) -> list[tuple[int, int]]:
    """About ``n`` crop origins spaced uniformly over the image (a grid matching its aspect ratio)."""
    h, w = shape[0] - crop, shape[1] - crop
    rows = max(1, round(np.sqrt(n * (h + 1) / (w + 1))))
    cols = max(1, round(n / rows))
    ys = np.linspace(0, h, rows).round().astype(int)
    xs = np.linspace(0, w, cols).round().astype(int)
    return [(int(y), int(x)) for y in ys for x in xs]


class Preprocessor:
    """Resize + crop + normalise, configured from a checkpoint so every caller does the same thing."""

    def __init__(self, config: PreprocessConfig = PreprocessConfig(), mean_image: np.ndarray | None = None):
        self.config = config
        self.mean_image = None if mean_image is None else np.asarray(mean_image, dtype=np.float32)
        self._mean = torch.tensor(config.mean, dtype=torch.float32).view(1, 3, 1, 1)
        self._std = torch.tensor(config.std, dtype=torch.float32).view(1, 3, 1, 1)

    def resize(self, rgb: np.ndarray) -> np.ndarray:
        """To short_side x short_side (squash), or the short side to short_side; area filter to shrink."""
        h, w = rgb.shape[:2]
        side = self.config.short_side
        if self.config.squash:
            size, smaller = (side, side), min(h, w) > side
        else:
            s = side / min(h, w)
            size, smaller = (max(side, round(w * s)), max(side, round(h * s))), s < 1
        if size == (w, h):
            return rgb
        return shrink(rgb, size) if smaller else cv2.resize(rgb, size, interpolation=cv2.INTER_LINEAR)

    def crops_to_tensor(self, resized: np.ndarray, offsets: list[tuple[int, int]]) -> torch.Tensor:
        """Cut ``offsets`` crops from a resized uint8 image and normalise them: (N, 3, crop, crop)."""
        c = self.config.crop_size
        crops = np.stack([resized[y:y + c, x:x + c] for y, x in offsets])
        return self.normalize(crops, resized.shape, offsets)

    def normalize(self, crops: np.ndarray, resized_shape: tuple[int, ...],
                  offsets: list[tuple[int, int]]) -> torch.Tensor:
        """uint8 crops (N, c, c, 3) cut at ``offsets`` of a resized image -> normalised float (N, 3, c, c)."""
        c = self.config.crop_size
        x = torch.from_numpy(np.ascontiguousarray(crops)).permute(0, 3, 1, 2).float().div_(255.0)
        if self.mean_image is not None:
            mean = self.mean_image
            if mean.shape[:2] != resized_shape[:2]:  # a source of another aspect ratio
                mean = cv2.resize(mean, (resized_shape[1], resized_shape[0]), interpolation=cv2.INTER_LINEAR)
            m = np.stack([mean[y:y + c, x_:x_ + c] for y, x_ in offsets])
            x -= torch.from_numpy(m).permute(0, 3, 1, 2)
        else:
            x -= self._mean
        return x.div_(self._std)

    def dense(self, rgb: np.ndarray, n_crops: int = 128) -> torch.Tensor:
        """About ``n_crops`` crops spaced uniformly over the resized image, as one batch."""
        resized = self.resize(rgb)
        return self.crops_to_tensor(resized, dense_offsets(resized.shape, self.config.crop_size, n_crops))

    def center(self, rgb: np.ndarray) -> torch.Tensor:
        resized = self.resize(rgb)
        c = self.config.crop_size
        return self.crops_to_tensor(resized, [((resized.shape[0] - c) // 2, (resized.shape[1] - c) // 2)])


def mean_image(resized_images: list[np.ndarray]) -> np.ndarray:
    """Per-scene mean image in [0, 1] (paper: subtracted from every input)."""
    shape = resized_images[0].shape
    acc = np.zeros(shape, dtype=np.float64)
    for img in resized_images:
        acc += (img if img.shape == shape else cv2.resize(img, (shape[1], shape[0]))) / 255.0
    return (acc / len(resized_images)).astype(np.float32)
