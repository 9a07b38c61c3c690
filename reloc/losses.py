"""PoseNet losses. Quaternion targets are unit length; q and -q are the same rotation, so the
orientation term takes the nearer of the two (walks that turn through ~360 degrees otherwise hit a
sign discontinuity whatever hemisphere rule the labels use)."""

from __future__ import annotations

import torch
from torch import nn


def position_term(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return torch.linalg.vector_norm(pred - target, dim=-1).mean()


def orientation_term(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """||q_hat - q|| with q the nearer of +-target (q_hat is the raw, unnormalised output)."""
    d_pos = torch.linalg.vector_norm(pred - target, dim=-1)
    d_neg = torch.linalg.vector_norm(pred + target, dim=-1)
    return torch.minimum(d_pos, d_neg).mean()


class BetaLoss(nn.Module):
    """Kendall et al. 2015: ||x_hat - x|| + beta * ||q_hat - q||, x in scene units."""

    def __init__(self, beta: float):
        super().__init__()
        self.beta = beta

    def forward(self, pos, quat, pos_t, quat_t) -> tuple[torch.Tensor, dict[str, float]]:
        lx, lq = position_term(pos, pos_t), orientation_term(quat, quat_t)
        return lx + self.beta * lq, {"l_pos": lx.item(), "l_rot": lq.item()}


class LearnedWeightingLoss(nn.Module):
    """Kendall & Cipolla 2017 homoscedastic weighting: L_x e^{-s_x} + s_x + L_q e^{-s_q} + s_q.
    ``position_scale`` divides L_x so the learned weights start in a scale-free range."""

    def __init__(self, position_scale: float = 1.0, s_x: float = 0.0, s_q: float = -3.0):
        super().__init__()
        self.position_scale = position_scale
        self.s_x = nn.Parameter(torch.tensor(s_x))
        self.s_q = nn.Parameter(torch.tensor(s_q))

    def forward(self, pos, quat, pos_t, quat_t) -> tuple[torch.Tensor, dict[str, float]]:
        lx = position_term(pos, pos_t) / self.position_scale
        lq = orientation_term(quat, quat_t)
        loss = lx * torch.exp(-self.s_x) + self.s_x + lq * torch.exp(-self.s_q) + self.s_q
        return loss, {"l_pos": lx.item() * self.position_scale, "l_rot": lq.item(),
                      "s_x": self.s_x.item(), "s_q": self.s_q.item()}


def make_loss(kind: str, beta: float, position_scale: float) -> nn.Module:
    if kind == "beta":
        return BetaLoss(beta)
    if kind == "learned":
        return LearnedWeightingLoss(position_scale)
    raise ValueError(f"unknown loss {kind!r}; expected 'beta' or 'learned'")
