"""PoseNet: backbone -> 2048-d "localization feature" -> orientation (a quaternion) and a position head.

The position head is one of two (``ModelConfig.head``):

- ``anchor`` (default): logits over anchors placed at the training cameras; the position is the most
  likely anchor. A regressor averages the places a view resembles and lands between them; picking one
  does not (Saha et al., BMVC 2018, without their per-anchor offsets, which overfit here).
- ``affine``: the paper's regressor, in normalised scene coordinates x = centre + scale * raw with the
  per-axis ``scale`` the training set's spread; this is the paper's initialisation "with weight norms
  proportional to each axis's spatial extent", made exact and kept fixed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from reloc.errors import ConfigError
from reloc.posenet.backbones.efficientnet_lite import efficientnet_lite0
from reloc.posenet.backbones.googlenet import GoogLeNet

BACKBONES = ("efficientnet_lite0", "googlenet")
HEADS = ("anchor", "affine")
FEATURE_DIM = 2048
AUX_WEIGHT = 0.3  # GoogLeNet's auxiliary losses, as in the paper
# the named outputs every inference backend (reloc.posenet.predict) returns
OUTPUTS = ("position", "quaternion", "feature", "anchor_logits")


@dataclass(frozen=True)
class ModelConfig:
    """Everything that shapes the network; stored in the checkpoint as ``meta["model"]``."""

    backbone: str = "efficientnet_lite0"
    head: str = "anchor"
    anchors: int = 256  # anchor head: logits over this many anchors (training caps it at one per camera)
    dropout: float = 0.2

    def __post_init__(self):
        if self.backbone not in BACKBONES:
            raise ConfigError(f"unknown backbone {self.backbone!r}; expected one of {', '.join(BACKBONES)}")
        if self.head not in HEADS:
            raise ConfigError(f"unknown head {self.head!r}; expected one of {', '.join(HEADS)}")


class PoseRegressor(nn.Module):
    """FC 2048 (the localization feature), one dropout draw, then two linear outputs read from it: the
    quaternion and the position (3 affine coordinates, or one logit per anchor)."""

    def __init__(self, in_dim: int, dropout: float, position_outputs: int = 3):
        super().__init__()
        self.fc = nn.Linear(in_dim, FEATURE_DIM)
        self.dropout = nn.Dropout(dropout)
        self.position = nn.Linear(FEATURE_DIM, position_outputs)
        self.wxyz = nn.Linear(FEATURE_DIM, 4)
        for layer in (self.position, self.wxyz):
            nn.init.normal_(layer.weight, std=0.01)
            nn.init.zeros_(layer.bias)
        with torch.no_grad():
            self.wxyz.bias[0] = 1.0  # start at the identity rotation

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(feature, position outputs, raw quaternion)."""
        f = F.relu(self.fc(x))
        h = self.dropout(f)
        return f, self.position(h), self.wxyz(h)


def farthest_point_anchors(points: np.ndarray, n: int) -> np.ndarray:
    """``n`` of ``points`` spread evenly: start nearest the centroid, then repeatedly the farthest."""
    n = min(n, len(points))
    chosen = [int(np.argmin(np.linalg.norm(points - points.mean(0), axis=1)))]
    dist = np.linalg.norm(points - points[chosen[0]], axis=1)
    while len(chosen) < n:
        chosen.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return points[chosen]


class PoseNet(nn.Module):
    def __init__(self, config: ModelConfig = ModelConfig(), pretrained: bool = True,
                 position_center=(0.0, 0.0, 0.0), position_scale=(1.0, 1.0, 1.0)):
        super().__init__()
        self.config = config
        if config.backbone == "efficientnet_lite0":
            self.backbone = efficientnet_lite0(pretrained)
            self.aux = nn.ModuleList()
        else:
            if pretrained:
                raise ConfigError("no GoogLeNet ImageNet weights exist here: googlenet trains from scratch "
                                 "(pass pretrained=False / --no-pretrained)")
            self.backbone = GoogLeNet()
            self.aux = nn.ModuleList([PoseRegressor(GoogLeNet.aux_dim, 0.5) for _ in range(2)])
        anchor_head = config.head == "anchor"
        self.head = PoseRegressor(self.backbone.feature_dim, config.dropout, config.anchors if anchor_head else 3)
        # anchor positions in scene units (set_anchors), None with the affine head
        self.register_buffer("anchors", torch.zeros(config.anchors, 3) if anchor_head else None)
        self.register_buffer("position_center", torch.tensor(position_center, dtype=torch.float32))
        self.register_buffer("position_scale", torch.tensor(position_scale, dtype=torch.float32))
        self.to(memory_format=torch.channels_last)  # NHWC convolutions are faster on CPUs

    def _denormalise(self, xyz: torch.Tensor) -> torch.Tensor:
        return self.position_center + self.position_scale * xyz.float()

    def set_anchors(self, positions: np.ndarray) -> None:
        """Spread the anchors over the training camera centres (scene units)."""
        chosen = farthest_point_anchors(np.asarray(positions, dtype=np.float64), len(self.anchors))
        self.anchors.copy_(torch.tensor(chosen, dtype=torch.float32))

    def nearest_anchor(self, positions: torch.Tensor) -> torch.Tensor:
        """(N,) index of the anchor nearest each position (scene units): the anchor head's target."""
        return torch.cdist(positions.float(), self.anchors).argmin(1)

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        """Returns ``position`` (N,3) in scene units, ``quaternion`` (N,4; unit length outside training,
        raw during it, as in the paper), ``feature`` (N,2048), with the anchor head ``anchor_logits``
        (N,A) (the position is the argmax's row of ``self.anchors``), and for GoogLeNet in training
        ``aux``: its auxiliary regressors' (position, quaternion) pairs."""
        out = self.backbone(images.contiguous(memory_format=torch.channels_last))
        feat, aux_feats = out if isinstance(out, tuple) else (out, [])
        f, position, q = self.head(feat)
        q = q.float()
        result = {"quaternion": q if self.training else F.normalize(q, dim=-1), "feature": f.float()}
        if self.anchors is None:
            result["position"] = self._denormalise(position)
        else:
            logits = position.float()
            result.update(anchor_logits=logits, position=self.anchors[logits.argmax(1)])
        if aux_feats:
            result["aux"] = [(self._denormalise(ax), aq.float()) for _, ax, aq in
                             (head(a) for head, a in zip(self.aux, aux_feats, strict=True))]
        return result
