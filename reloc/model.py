"""PoseNet: backbone -> 2048-d "localization feature" -> affine 7-d regressor (xyz + quaternion).

Positions are regressed in normalised scene coordinates: x = centre + scale * raw, with the per-axis
``scale`` the training set's spread along that axis. This is the paper's initialisation of the
position layer "with weight norms proportional to each axis's spatial extent", made exact and kept
fixed, so the regressor starts in the right range whatever the scene's units.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from reloc.backbones.efficientnet_lite import efficientnet_lite0
from reloc.backbones.googlenet import GoogLeNet

BACKBONES = ("efficientnet_lite0", "googlenet")
FEATURE_DIM = 2048
AUX_WEIGHT = 0.3  # GoogLeNet's auxiliary losses, as in the paper


def channels_last(x: torch.Tensor) -> torch.Tensor:
    return x.contiguous(memory_format=torch.channels_last) if x.dim() == 4 else x


class PoseRegressor(nn.Module):
    """FC 2048 (the localization feature) followed by affine position and orientation outputs."""

    def __init__(self, in_dim: int, dropout: float, normalize: bool = False):
        super().__init__()
        self.normalize = normalize
        self.fc = nn.Linear(in_dim, FEATURE_DIM)
        self.dropout = nn.Dropout(dropout)
        self.xyz = nn.Linear(FEATURE_DIM, 3)
        self.wxyz = nn.Linear(FEATURE_DIM, 4)
        nn.init.normal_(self.xyz.weight, std=0.01)
        nn.init.zeros_(self.xyz.bias)
        nn.init.normal_(self.wxyz.weight, std=0.01)
        with torch.no_grad():
            self.wxyz.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0]))

    def feature(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.fc(x))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        f = self.feature(x)
        h = self.dropout(f)
        if self.normalize:
            # Unfamiliar views give weaker activations (test/train feature norm ~0.8 on rooftop), which an
            # affine regressor turns into poses pulled towards the scene mean; regress from the direction.
            h = F.normalize(h, dim=-1) * FEATURE_DIM ** 0.5
        return self.xyz(h), self.wxyz(h), f


class AnchorPositionHead(nn.Module):
    """Position as "which anchor, and how far from it" (Saha et al., BMVC 2018): logits over anchor
    positions spread along the training cameras, plus (optionally) a 3-d offset per anchor. A plain affine
    regressor averages the places a view resembles and lands between them; picking one anchor and
    refining locally does not."""

    def __init__(self, n_anchors: int, offsets: bool = True):
        """``offsets=False``: the position is the chosen anchor itself (no per-anchor refinement)."""
        super().__init__()
        self.logits = nn.Linear(FEATURE_DIM, n_anchors)
        self.offsets = nn.Linear(FEATURE_DIM, 3 * n_anchors) if offsets else None
        if offsets:
            nn.init.normal_(self.offsets.weight, std=0.01)
            nn.init.zeros_(self.offsets.bias)
        self.register_buffer("anchors", torch.zeros(n_anchors, 3))  # normalised scene coordinates

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(logits (N, A), anchors + offsets (N, A, 3)), normalised coordinates."""
        if self.offsets is None:
            return self.logits(h).float(), self.anchors.expand(len(h), -1, -1)
        return self.logits(h).float(), self.anchors + self.offsets(h).float().view(len(h), -1, 3)


def farthest_point_anchors(points: np.ndarray, n: int) -> np.ndarray:
    """``n`` of ``points`` spread evenly: start nearest the centroid, then repeatedly the farthest."""
    n = min(n, len(points))
    chosen = [int(np.argmin(np.linalg.norm(points - points.mean(0), axis=1)))]
    dist = np.linalg.norm(points - points[chosen[0]], axis=1)
    while len(chosen) < n:
        chosen.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return points[chosen]


class SpatialPool(nn.Module):
    """1x1 conv to few channels, then average pooling to a small grid, flattened: unlike global pooling
    it keeps *where* things are in the image, which carries the parallax that position depends on."""

    def __init__(self, c_in: int, channels: int, grid: int):
        super().__init__()
        self.reduce = nn.Sequential(nn.Conv2d(c_in, channels, 1, bias=False), nn.BatchNorm2d(channels),
                                    nn.ReLU(inplace=True))
        self.grid = grid
        self.out_dim = channels * grid * grid

    def forward(self, fmap: torch.Tensor) -> torch.Tensor:
        return torch.flatten(F.adaptive_avg_pool2d(self.reduce(fmap), self.grid), 1)


class PoseNet(nn.Module):
    def __init__(self, backbone: str = "efficientnet_lite0", pretrained: bool = True, dropout: float = 0.2,
                 position_center=(0.0, 0.0, 0.0), position_scale=(1.0, 1.0, 1.0), spatial_grid: int = 0,
                 feature_norm: bool = False, anchors: int = 0, anchor_offsets: bool = True):
        super().__init__()
        if backbone not in BACKBONES:
            raise ValueError(f"unknown backbone {backbone!r}; expected one of {', '.join(BACKBONES)}")
        self.backbone_name = backbone
        if backbone == "efficientnet_lite0":
            self.backbone = efficientnet_lite0(pretrained)
            self.aux = nn.ModuleList()
        else:
            if pretrained:
                raise ValueError("no GoogLeNet ImageNet weights exist here: googlenet trains from scratch "
                                 "(pass pretrained=False / --no-pretrained)")
            self.backbone = GoogLeNet()
            self.aux = nn.ModuleList([PoseRegressor(GoogLeNet.aux_dim, 0.5) for _ in range(2)])
        self.spatial_grid = spatial_grid
        self.feature_norm = feature_norm
        if spatial_grid:
            if backbone != "efficientnet_lite0":
                raise ValueError("spatial_grid is only supported for efficientnet_lite0")
            self.pool = SpatialPool(self.backbone.feature_dim, 64, spatial_grid)
            self.head = PoseRegressor(self.pool.out_dim, dropout, feature_norm)
        else:
            self.head = PoseRegressor(self.backbone.feature_dim, dropout, feature_norm)
        self.anchor_head = AnchorPositionHead(anchors, anchor_offsets) if anchors else None
        self.register_buffer("position_center", torch.tensor(position_center, dtype=torch.float32))
        self.register_buffer("position_scale", torch.tensor(position_scale, dtype=torch.float32))
        # NHWC convolutions are 1.6x faster than NCHW on a 2-core AVX-512 CPU, training and inference
        self.to(memory_format=torch.channels_last)

    def _denormalise(self, xyz: torch.Tensor) -> torch.Tensor:
        return self.position_center + self.position_scale * xyz.float()

    def set_anchors(self, positions: np.ndarray) -> None:
        """Spread the anchors over the training camera centres (scene units)."""
        chosen = farthest_point_anchors(np.asarray(positions, dtype=np.float64), len(self.anchor_head.anchors))
        normalised = (torch.tensor(chosen, dtype=torch.float32) - self.position_center) / self.position_scale
        self.anchor_head.anchors.copy_(normalised)

    def anchor_distances(self, positions: torch.Tensor) -> torch.Tensor:
        """(N, A) distances in scene units from each position to each anchor."""
        anchors = self._denormalise(self.anchor_head.anchors)
        return torch.cdist(positions.float(), anchors)

    def anchor_spacing(self) -> float:
        """Median distance (scene units) from an anchor to its nearest other anchor."""
        anchors = self._denormalise(self.anchor_head.anchors)
        d = torch.cdist(anchors, anchors) + torch.eye(len(anchors)) * 1e9
        return float(d.min(1).values.median())

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        """Returns ``position`` (N,3) in scene units, ``quaternion`` (N,4; unit length outside training,
        raw during it, as in the paper), ``feature`` (N,2048), for GoogLeNet in training ``aux``, and
        with an anchor head ``anchor_logits`` (N,A) and ``anchor_positions`` (N,A,3, scene units)."""
        return self.forward_from_frozen(self.frozen_features(images))

    def frozen_features(self, images: torch.Tensor) -> torch.Tensor:
        """What the frozen first backbone blocks make of the images (the images themselves when nothing
        is frozen); ``forward`` = ``forward_from_frozen(frozen_features(images))``."""
        return self.backbone.frozen_part(channels_last(images)) if self.has_frozen_blocks() else images

    def forward_from_frozen(self, h: torch.Tensor) -> dict[str, torch.Tensor]:
        h = channels_last(h)
        if self.spatial_grid:
            out = self.pool(self.backbone.top_feature_map(h))
        elif hasattr(self.backbone, "features_from_frozen"):
            out = self.backbone.features_from_frozen(h)
        else:
            out = self.backbone(h)
        feat, aux_feats = out if isinstance(out, tuple) else (out, [])
        xyz, q, f = self.head(feat)
        q = q.float()
        result = {"position": self._denormalise(xyz), "quaternion": q if self.training else F.normalize(q, dim=-1),
                  "feature": f.float()}
        if self.anchor_head is not None:
            logits, candidates = self.anchor_head(self.head.dropout(f))
            candidates = self._denormalise(candidates)
            best = logits.argmax(1)
            result.update(anchor_logits=logits, anchor_positions=candidates,
                          position=candidates[torch.arange(len(best)), best])
        if aux_feats:
            result["aux"] = [(self._denormalise(ax), aq.float()) for ax, aq, _ in
                             (head(a) for head, a in zip(self.aux, aux_feats, strict=True))]
        return result

    def has_frozen_blocks(self) -> bool:
        return bool(getattr(self.backbone, "n_frozen", 0))

    def freeze_backbone_blocks(self, n: int) -> None:
        if n <= 0:
            return
        if not hasattr(self.backbone, "freeze_first"):
            raise ValueError(f"--freeze is only supported for efficientnet_lite0, not {self.backbone_name}")
        self.backbone.freeze_first(n)
