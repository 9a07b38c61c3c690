"""GoogLeNet (Szegedy et al. 2015), the paper's backbone, in plain torch.

No GoogLeNet ImageNet weights are available here, so this backbone always trains from scratch.
As in PoseNet, the two auxiliary classifiers become pose regressors used only in training: the
backbone returns (main feature, [aux features]) in training mode and the main feature at test.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def _conv(c_in: int, c_out: int, k: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, k, stride, k // 2, bias=False),
                         nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class Inception(nn.Module):
    def __init__(self, c_in: int, c1: int, c3r: int, c3: int, c5r: int, c5: int, cp: int):
        super().__init__()
        self.b1 = _conv(c_in, c1, 1)
        self.b3 = nn.Sequential(_conv(c_in, c3r, 1), _conv(c3r, c3, 3))
        self.b5 = nn.Sequential(_conv(c_in, c5r, 1), _conv(c5r, c5, 5))
        self.bp = nn.Sequential(nn.MaxPool2d(3, 1, 1), _conv(c_in, cp, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.b1(x), self.b3(x), self.b5(x), self.bp(x)], 1)


class AuxFeature(nn.Module):
    """Auxiliary branch: 5x5/3 avg pool -> 1x1 conv 128 -> FC 1024 (the paper puts the pose FC after)."""

    def __init__(self, c_in: int):
        super().__init__()
        self.conv = _conv(c_in, 128, 1)
        self.fc = nn.Linear(128 * 4 * 4, 1024)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv(F.adaptive_avg_pool2d(x, 4))
        return F.relu(self.fc(torch.flatten(x, 1)))


class GoogLeNet(nn.Module):
    feature_dim = 1024
    aux_dim = 1024

    def __init__(self):
        super().__init__()
        self.stem = nn.Sequential(
            _conv(3, 64, 7, 2), nn.MaxPool2d(3, 2, ceil_mode=True),
            _conv(64, 64, 1), _conv(64, 192, 3), nn.MaxPool2d(3, 2, ceil_mode=True),
        )
        self.i3a, self.i3b = Inception(192, 64, 96, 128, 16, 32, 32), Inception(256, 128, 128, 192, 32, 96, 64)
        self.pool3 = nn.MaxPool2d(3, 2, ceil_mode=True)
        self.i4a = Inception(480, 192, 96, 208, 16, 48, 64)
        self.i4b = Inception(512, 160, 112, 224, 24, 64, 64)
        self.i4c = Inception(512, 128, 128, 256, 24, 64, 64)
        self.i4d = Inception(512, 112, 144, 288, 32, 64, 64)
        self.i4e = Inception(528, 256, 160, 320, 32, 128, 128)
        self.pool4 = nn.MaxPool2d(3, 2, ceil_mode=True)
        self.i5a = Inception(832, 256, 160, 320, 32, 128, 128)
        self.i5b = Inception(832, 384, 192, 384, 48, 128, 128)
        self.aux1, self.aux2 = AuxFeature(512), AuxFeature(528)

    def forward(self, x: torch.Tensor):
        x = self.pool3(self.i3b(self.i3a(self.stem(x))))
        a = self.i4a(x)
        aux1 = self.aux1(a) if self.training else None
        d = self.i4d(self.i4c(self.i4b(a)))
        aux2 = self.aux2(d) if self.training else None
        x = self.i5b(self.i5a(self.pool4(self.i4e(d))))
        feat = torch.flatten(F.adaptive_avg_pool2d(x, 1), 1)
        return (feat, [aux1, aux2]) if self.training else feat
