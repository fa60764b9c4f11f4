"""The PLDM training objective (low level), coefficients of the released Diverse Maze code.

L = gamma_roll * L_roll + gamma_tf * L_tf                 (prediction, observation channels)
  + std_coeff * VICReg-std(z_1) + cov_coeff * VICReg-cov(z_1)   (frame-1 latents across batch)
  + std_time_coeff * temporal-std(z_2..z_T)                (per sample, std over time)
  + idm_coeff * ||IDM(z_t, z_t+1) - a_t||^2                (fixed random head: only the encoder learns)
  + proprio_coeff * velocity-plane prediction MSE

The paper writes L1 distances; the code (which produced the numbers) uses MSE: `distance`
chooses, MSE by default.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from hwm.maze.pldm import PLDM


@dataclass
class PLDMLossConfig:
    gamma_roll: float = 1.0  # rollout prediction from frame 1 (paper table: 1.0)
    gamma_tf: float = 0.0  # teacher-forced one-step prediction (paper table: 0.0)
    std_coeff: float = 29.41  # VICReg std hinge on frame-1 latents (alpha)
    cov_coeff: float = 17.87  # VICReg covariance on frame-1 latents (beta)
    std_time_coeff: float = 2.92  # per-sample std over time (lambda; paper table says 2.80)
    idm_coeff: float = 4.81  # inverse dynamics through a fixed random head (omega)
    proprio_coeff: float = 2.42  # velocity-plane prediction
    std_margin: float = 1.0  # hinge target for both std terms
    distance: str = "mse"  # "mse" (code) or "l1" (paper text) for the prediction terms
    idm_seed: int = 0  # seed of the fixed random inverse-dynamics head


class FixedInverseDynamicsHead(nn.Module):
    """(z_t, z_t+1) observation channels -> action; random, frozen (requires_grad False)."""

    def __init__(self, latent_channels: int, action_dim: int, seed: int = 0, hidden: int = 32):
        super().__init__()
        gen = torch.Generator().manual_seed(seed)
        self.conv = nn.Conv2d(2 * latent_channels, hidden, 3, 1, 1)
        self.fc = nn.Linear(hidden, action_dim)
        with torch.no_grad():  # default-like uniform init, from its own generator
            for layer in (self.conv, self.fc):
                bound = 1.0 / layer.weight[0].numel() ** 0.5  # 1 / sqrt(fan_in)
                layer.weight.uniform_(-bound, bound, generator=gen)
                layer.bias.uniform_(-bound, bound, generator=gen)
        self.requires_grad_(False)

    def forward(self, z_t: torch.Tensor, z_next: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.conv(torch.cat([z_t, z_next], dim=1)))  # (N, hidden, h, w)
        return self.fc(h.mean(dim=(2, 3)))  # (N, A)


def _dist(a: torch.Tensor, b: torch.Tensor, kind: str) -> torch.Tensor:
    return F.mse_loss(a, b) if kind == "mse" else F.l1_loss(a, b)


def vicreg_std(z: torch.Tensor, margin: float) -> torch.Tensor:
    """z (N, D): mean hinge on the per-dimension std across N."""
    std = torch.sqrt(z.var(dim=0) + 1e-4)
    return F.relu(margin - std).mean()


def vicreg_cov(z: torch.Tensor) -> torch.Tensor:
    """z (N, D): sum of squared off-diagonal covariances / D.

    sum_ij C_ij^2 = ||Zc^T Zc||_F^2 / (N-1)^2 = ||Zc Zc^T||_F^2 / (N-1)^2, so the N x N Gram
    matrix gives the same number as the D x D covariance (D = 29,584 in the paper config) at a
    fraction of the cost.
    """
    N, D = z.shape
    zc = z - z.mean(dim=0)
    gram = zc @ zc.T  # (N, N)
    total = (gram**2).sum() / (N - 1) ** 2
    diag = ((zc**2).sum(dim=0) / (N - 1)) ** 2  # C_ii^2, (D,)
    return (total - diag.sum()) / D


def pldm_loss(
    model: PLDM,
    obs: torch.Tensor,
    vel: torch.Tensor,
    action: torch.Tensor,
    cfg: PLDMLossConfig,
    idm_head: FixedInverseDynamicsHead | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """obs (B, T, 3, H, W), vel (B, T, P), action (B, T-1, A), all normalised.

    Returns (total loss, dict of the unweighted terms, detached).
    """
    B, T = obs.shape[:2]
    C = model.obs_channels
    z = model.encode(obs.flatten(0, 1), vel.flatten(0, 1))  # (B*T, C+P, h, w)
    z = z.unflatten(0, (B, T))  # (B, T, C+P, h, w)
    terms: dict[str, torch.Tensor] = {}
    total = z.new_zeros(())

    # prediction: autoregressive rollout from frame 1, targets frames 2..T
    z_hat = model.rollout(z[:, 0], action)  # (B, T-1, C+P, h, w)
    terms["roll"] = _dist(z_hat[:, :, :C], z[:, 1:, :C], cfg.distance)
    terms["proprio"] = _dist(z_hat[:, :, C:], z[:, 1:, C:], cfg.distance)
    total = total + cfg.gamma_roll * terms["roll"] + cfg.proprio_coeff * terms["proprio"]
    if cfg.gamma_tf > 0:
        z_tf = model.predict(z[:, :-1].flatten(0, 1), action.flatten(0, 1)).unflatten(0, (B, T - 1))
        terms["tf"] = _dist(z_tf[:, :, :C], z[:, 1:, :C], cfg.distance)
        total = total + cfg.gamma_tf * terms["tf"]

    # anti-collapse on the encoder's observation channels
    z1 = z[:, 0, :C].flatten(1)  # (B, D)
    terms["std"] = vicreg_std(z1, cfg.std_margin)
    terms["cov"] = vicreg_cov(z1)
    z_time = z[:, 1:, :C].flatten(2)  # (B, T-1, D)
    std_t = torch.sqrt(z_time.var(dim=1) + 1e-4)  # (B, D)
    terms["std_time"] = F.relu(cfg.std_margin - std_t).mean()
    total = total + cfg.std_coeff * terms["std"] + cfg.cov_coeff * terms["cov"]
    total = total + cfg.std_time_coeff * terms["std_time"]

    if cfg.idm_coeff > 0 and idm_head is not None:
        a_hat = idm_head(z[:, :-1, :C].flatten(0, 1), z[:, 1:, :C].flatten(0, 1))  # (B*(T-1), A)
        terms["idm"] = F.mse_loss(a_hat, action.flatten(0, 1))
        total = total + cfg.idm_coeff * terms["idm"]

    terms["latent_std"] = torch.sqrt(z1.var(dim=0) + 1e-4).mean()  # monitor: collapse -> 0
    return total, {k: v.detach() for k, v in terms.items()}


def predictor_finetune_loss(model: PLDM, obs: torch.Tensor, vel: torch.Tensor, action: torch.Tensor,
                            proprio_coeff: float = 1.0) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Second phase (CPU profiles): the encoder is frozen and only the predictor trains, on the
    rollout error *relative to the copy-the-first-frame baseline* plus the velocity planes.

    Why: in the joint objective the observation-channel rollout term is ~1e-2 while the VICReg
    and velocity terms are ~1-30, so a short joint run leaves a predictor no better than "the
    latent stays the same"; dividing by the copy error makes the motion of the agent the signal.
    """
    B, T = obs.shape[:2]
    C = model.obs_channels
    with torch.no_grad():
        z = model.encode(obs.flatten(0, 1), vel.flatten(0, 1)).unflatten(0, (B, T))  # (B, T, C+P, h, w)
        copy_err = F.mse_loss(z[:, :1, :C].expand(-1, T - 1, -1, -1, -1), z[:, 1:, :C])
    z_hat = model.rollout(z[:, 0], action)  # (B, T-1, C+P, h, w)
    roll = F.mse_loss(z_hat[:, :, :C], z[:, 1:, :C])
    proprio = F.mse_loss(z_hat[:, :, C:], z[:, 1:, C:])
    rel = roll / copy_err.clamp_min(1e-12)
    terms = {"roll": roll.detach(), "roll_vs_copy": rel.detach(), "proprio": proprio.detach()}
    return rel + proprio_coeff * proprio, terms
