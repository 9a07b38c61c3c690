"""Training on a bank of augmented views pushed once through the frozen backbone blocks.

With the first backbone blocks frozen, their output for a given augmented view never changes, yet a
plain training step recomputes it every time: at ``--freeze 8`` that is half the cost of a step on a
2-core CPU without AMX. A ``ViewBank`` renders ``views`` augmented views of every training frame (the
same crops, jitter and synthetic turns as plain training, with matching labels), runs the frozen part on
each once, and keeps the result (float16). Each step then draws one stored view per frame and runs only
the trainable part. The price is a fixed set of augmentations instead of fresh ones every epoch.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from tqdm import tqdm

from reloc.model import PoseNet
from reloc.predict import autocast

# draw(frame indices, rng) -> (images, positions, quaternions): one augmented training batch
DrawBatch = Callable[[np.ndarray, np.random.Generator], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]


class ViewBank:
    def __init__(self, features: torch.Tensor, positions: torch.Tensor, quaternions: torch.Tensor):
        self.features = features  # (frames, views, C, H, W) float16: the frozen blocks' output
        self.positions = positions  # (frames, views, 3) labels of each view
        self.quaternions = quaternions  # (frames, views, 4)

    @property
    def views(self) -> int:
        return self.features.shape[1]

    @classmethod
    @torch.no_grad()
    def build(cls, model: PoseNet, draw: DrawBatch, n_frames: int, views: int, batch_size: int,
              rng: np.random.Generator, bf16: bool = False, quiet: bool = False) -> ViewBank:
        feats, pos, quat = [], [], []
        frames = np.arange(n_frames)
        for _ in tqdm(range(views), desc="view bank (frozen blocks, once)", disable=quiet, leave=False):
            f_k, p_k, q_k = [], [], []
            for start in range(0, n_frames, batch_size):
                images, p, q = draw(frames[start:start + batch_size], rng)
                with autocast(bf16):
                    f_k.append(model.frozen_features(images).to(torch.float16))
                p_k.append(p)
                q_k.append(q)
            feats.append(torch.cat(f_k))
            pos.append(torch.cat(p_k))
            quat.append(torch.cat(q_k))
        return cls(torch.stack(feats, 1), torch.stack(pos, 1), torch.stack(quat, 1))

    def batch(self, idx: np.ndarray, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One stored view of each frame in ``idx``, chosen at random: (frozen features, positions, quaternions)."""
        idx = torch.as_tensor(np.asarray(idx), dtype=torch.long)
        k = torch.as_tensor(rng.integers(0, self.views, len(idx)), dtype=torch.long)
        return self.features[idx, k].float(), self.positions[idx, k], self.quaternions[idx, k]
