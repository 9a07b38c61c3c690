"""PoseNet losses. Quaternion targets are unit length; q and -q are the same rotation, so the
orientation term takes the nearer of the two (walks that turn through ~360 degrees otherwise hit a
sign discontinuity whatever hemisphere rule the labels use).

The position term is the regression error with the affine head; with the anchor head it is a
classification loss towards the anchor nearest the true position instead (``pose_loss``)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from reloc.errors import ConfigError
from reloc.posenet.network import AUX_WEIGHT


def position_term(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return torch.linalg.vector_norm(pred - target, dim=-1).mean()


def orientation_term(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """||q_hat - q|| with q the nearer of +-target (q_hat is the raw, unnormalised output)."""
    d_pos = torch.linalg.vector_norm(pred - target, dim=-1)
    d_neg = torch.linalg.vector_norm(pred + target, dim=-1)
    return torch.minimum(d_pos, d_neg).mean()


class BetaLoss(nn.Module):
    """Kendall et al. 2015: ||x_hat - x|| + beta * ||q_hat - q||, x in scene units; ``pos=None``: the
    orientation term alone."""

    def __init__(self, beta: float):
        super().__init__()
        self.beta = beta

    def forward(self, pos, quat, pos_t, quat_t) -> tuple[torch.Tensor, dict[str, float]]:
        lq = orientation_term(quat, quat_t)
        if pos is None:
            return self.beta * lq, {"l_rot": lq.item()}
        lx = position_term(pos, pos_t)
        return lx + self.beta * lq, {"l_pos": lx.item(), "l_rot": lq.item()}


class LearnedWeightingLoss(nn.Module):
    """Kendall & Cipolla 2017 homoscedastic weighting: L_x e^{-s_x} + s_x + L_q e^{-s_q} + s_q.
    ``position_scale`` divides L_x so the learned weights start in a scale-free range; ``pos=None``: the
    orientation part alone."""

    def __init__(self, position_scale: float = 1.0):
        super().__init__()
        self.position_scale = position_scale
        self.s_x = nn.Parameter(torch.tensor(0.0))
        self.s_q = nn.Parameter(torch.tensor(-3.0))

    def forward(self, pos, quat, pos_t, quat_t) -> tuple[torch.Tensor, dict[str, float]]:
        lq = orientation_term(quat, quat_t)
        loss = lq * torch.exp(-self.s_q) + self.s_q
        parts = {"l_rot": lq.item(), "s_q": self.s_q.item()}
        if pos is not None:
            lx = position_term(pos, pos_t) / self.position_scale
            loss = loss + lx * torch.exp(-self.s_x) + self.s_x
            parts.update(l_pos=lx.item() * self.position_scale, s_x=self.s_x.item())
        return loss, parts


def make_loss(kind: str, beta: float, position_scale: float) -> nn.Module:
    if kind == "beta":
        return BetaLoss(beta)
    if kind == "learned":
        return LearnedWeightingLoss(position_scale)
    raise ConfigError(f"unknown loss {kind!r}; expected 'beta' or 'learned'")


def pose_loss(out: dict, pos_t: torch.Tensor, quat_t: torch.Tensor, loss_fn: nn.Module,
              anchor_target: torch.Tensor | None = None, smoothing: float = 0.0) -> tuple[torch.Tensor, dict]:
    """The training loss of one forward pass ``out`` of PoseNet. ``anchor_target``: (N,) index of the
    anchor nearest each true position (anchor head), trained by cross-entropy with label smoothing."""
    if anchor_target is None:
        loss, parts = loss_fn(out["position"], out["quaternion"], pos_t, quat_t)
    else:
        loss, parts = loss_fn(None, out["quaternion"], pos_t, quat_t)
        anchor_loss = F.cross_entropy(out["anchor_logits"], anchor_target, label_smoothing=smoothing)
        loss = loss + anchor_loss
        parts["l_anchor"] = anchor_loss.item()
    for ax, aq in out.get("aux", []):  # GoogLeNet's auxiliary regressors, training only
        aux_loss, _ = loss_fn(ax, aq, pos_t, quat_t)
        loss = loss + AUX_WEIGHT * aux_loss
    return loss, parts
