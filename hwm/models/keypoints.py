"""Keypoint world-model parts two families share (Push-T's block, the Franka's cube and drawer):
a soft-argmax keypoint encoder, a decoder that redraws the frame from Gaussian blobs at the
keypoints, and the residual MLP predictor. Each takes its family's config by field name (the
fields each one reads are in its docstring). Imports no family."""
from __future__ import annotations

import torch
import torch.nn as nn

from hwm.models.common import soft_argmax


def blobs(points: torch.Tensor, size: int, std: float) -> torch.Tensor:
    """points (B, N, 2) in [-1, 1] (x right, y down) -> Gaussian maps (B, N, size, size)."""
    c = (torch.arange(size, dtype=points.dtype, device=points.device) + 0.5) / size * 2 - 1
    gx = torch.exp(-(c[None, None, :] - points[..., :1]) ** 2 / (2 * std**2))  # (B, N, size) over columns
    gy = torch.exp(-(c[None, None, :] - points[..., 1:]) ** 2 / (2 * std**2))  # over rows
    return gy[..., :, None] * gx[..., None, :]


def spread_terms(p: torch.Tensor, std_target: float, sep_sigma: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Keypoints p (B, 2K) -> (std, sep): a hinge on each coordinate's std over the batch (VICReg's
    variance term: a keypoint parked on a static spot gets no reconstruction gradient; this moves
    it) and the keypoints' mutual repulsion within a frame (a Gaussian of their distance)."""
    std = torch.relu(std_target - p.std(dim=0)).mean()
    pts = p.view(len(p), -1, 2)
    d2 = ((pts[:, :, None] - pts[:, None]) ** 2).sum(-1)  # (B, K, K)
    K = pts.shape[1]
    sep = (torch.exp(-d2 / (2 * sep_sigma**2)).sum(dim=(1, 2)) - K).mean() / max(1, K * (K - 1))
    return std, sep


def conv_stack(c_in: int, layers, kernel: int | None = None) -> tuple[nn.Sequential, int]:
    mods: list[nn.Module] = []
    for spec in layers:
        c_out, k, stride, pad = spec if kernel is None else (spec, kernel, 1, kernel // 2)
        mods += [nn.Conv2d(c_in, c_out, k, stride, pad), nn.GroupNorm(max(1, c_out // 4), c_out), nn.ReLU()]
        c_in = c_out
    return nn.Sequential(*mods), c_in


class KeypointEncoder(nn.Module):
    """A conv trunk, one heatmap per keypoint, soft-argmax. cfg: keypoints, trunk_layers, heat_gain."""

    def __init__(self, cfg: PushTWMConfig):
        super().__init__()
        self.trunk, c = conv_stack(3, cfg.trunk_layers)
        self.heat = nn.Conv2d(c, cfg.keypoints, 1)
        self.heat_gain = nn.Parameter(torch.tensor(float(cfg.heat_gain)))

    def forward(self, obs: torch.Tensor, with_logits: bool = False):
        """obs (B, H, W, 3) uint8 -> keypoints (B, 2K) in [-1, 1], x right, y down[, heatmap logits (B, K, s, s)]."""
        x = obs.permute(0, 3, 1, 2).float() / 255.0 - 0.5
        logits = self.heat_gain * self.heat(self.trunk(x))
        p, _ = soft_argmax(logits, 1.0)  # y up
        p = (p * torch.tensor([1.0, -1.0], device=p.device)).flatten(1)
        return (p, logits) if with_logits else p


class BlobDecoder(nn.Module):
    """Keypoints and one known point (Push-T's agent, the Franka's hand) -> the frame at recon_size²
    (RGB in [0, 1]). cfg: keypoints, recon_size, blob_std, decoder_channels, decoder_kernel."""

    def __init__(self, cfg: PushTWMConfig):
        super().__init__()
        self.cfg = cfg
        self.net, c = conv_stack(cfg.keypoints + 1, cfg.decoder_channels, cfg.decoder_kernel)
        self.out = nn.Conv2d(c, 3, cfg.decoder_kernel, 1, cfg.decoder_kernel // 2)

    def forward(self, p: torch.Tensor, known_xy: torch.Tensor) -> torch.Tensor:
        pts = torch.cat([p.view(len(p), -1, 2), known_xy[:, None]], dim=1)  # (B, K+1, 2)
        return torch.sigmoid(self.out(self.net(blobs(pts, self.cfg.recon_size, self.cfg.blob_std))))


def residual_mlp(d_in: int, hidden: int, depth: int, d_out: int) -> nn.Sequential:
    """`depth` ReLU layers of `hidden`, then a linear head initialised to zero: a predictor of z + net(.)
    built on it starts as "nothing moves"."""
    layers: list[nn.Module] = []
    for _ in range(depth):
        layers += [nn.Linear(d_in, hidden), nn.ReLU()]
        d_in = hidden
    layers.append(nn.Linear(d_in, d_out))
    nn.init.zeros_(layers[-1].weight)
    nn.init.zeros_(layers[-1].bias)
    return nn.Sequential(*layers)


class Predictor(nn.Module):
    """(z (B, D), a (B, step_action_dim) or a condition (B, cond_dim)) -> z' = z + MLP(z, a).
    cfg: state_dim, step_action_dim, hidden, depth."""

    def __init__(self, cfg: PushTWMConfig, cond_dim: int | None = None):
        super().__init__()
        d_in = cfg.state_dim + (cfg.step_action_dim if cond_dim is None else cond_dim)
        self.net = residual_mlp(d_in, cfg.hidden, cfg.depth, cfg.state_dim)

    def forward(self, z: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return z + self.net(torch.cat([z, cond], dim=1))
