"""Keypoint latent world model: the CPU-trainable low level (a PLDM variant, not the paper's).

Why it exists: the paper's conv predictor over a spatial latent, trained for the minutes a 2-core
CPU allows, predicts the velocity planes but never moves the agent's features, so every planner
using it acts at chance (docs/experiments.md). Here the encoder puts the agent's position where
motion is a vector addition, and the layout beside it:

    encoder(frame) -> trunk features F (Ct, s, s)
        keypoints  p = soft-argmax of K heatmaps over F     (K, 2) image coords x coord_scale
        map        m = 1x1 conv of F, average-pooled          (Cm, g, g)
    state z = [p (2K) | velocity (P, normalised, as PLDM's planes) | m (Cm*g*g)]   flat vector
    predictor(z, a): a glimpse of m around each keypoint (G x G bilinear samples) and
        (p, v, a) -> MLP -> (dp, dv);   z' = [p + dp, v + dv, m]   (the map is carried unchanged)

The planning cost reads the first `obs_channels` = 2K entries (the keypoints), as the PLDM cost
reads the observation channels. Trained from pixels and velocity only (hwm.maze.keypoint
objective below): no position labels. The same interface as `PLDM` (encode / predict / rollout /
normalisation / save / load), so planners, evaluation and the high level use it unchanged.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from hwm.models.common import autoregressive, load_state_arrays, soft_argmax, state_arrays
from hwm.maze.normalization import Normalization, default_stats


@dataclass
class KeypointConfig:
    image_size: int = 64  # square input frames (H = W)
    in_channels: int = 3
    # trunk convs (out_channels, kernel, stride, padding), GroupNorm+ReLU after each
    trunk_layers: tuple = ((16, 5, 2, 2), (16, 3, 1, 1))
    keypoints: int = 1  # K heatmaps (the maze has one moving body)
    coord_scale: float = 5.0  # keypoint coordinates span [-scale, scale] (maze: 5 = world cells)
    map_channels: int = 4  # Cm: layout features beside the keypoints
    map_size: int = 16  # g: the map is average-pooled to g x g
    glimpse: int = 5  # G: glimpse grid side (G x G samples of the map around each keypoint)
    glimpse_span: float = 1.0  # half-width of the glimpse, in keypoint units (maze: cells)
    proprio_dim: int = 2  # velocity (normalised)
    action_dim: int = 2
    hidden: int = 128  # predictor MLP width
    depth: int = 2  # predictor hidden layers
    dp_scale: float = 0.25  # the MLP's position output is multiplied by this (max motion per step)
    channels_per_group: int = 4
    heat_gain: float = 5.0  # initial softmax gain of the heatmaps (learned)
    kind: str = "keypoint"

    @property
    def latent_channels(self) -> int:  # entries the planning cost compares
        return 2 * self.keypoints

    @property
    def latent_size(self) -> int:  # not a spatial latent; kept for callers that branch on it
        return 0

    @property
    def state_dim(self) -> int:
        return 2 * self.keypoints + self.proprio_dim + self.map_channels * self.map_size**2

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "KeypointConfig":
        d = dict(d)
        d["trunk_layers"] = tuple(tuple(int(v) for v in layer) for layer in d["trunk_layers"])
        return cls(**d)


def maze_config() -> KeypointConfig:
    return KeypointConfig()


class KeypointEncoder(nn.Module):
    def __init__(self, cfg: KeypointConfig):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = cfg.in_channels
        for c_out, k, stride, pad in cfg.trunk_layers:
            layers += [nn.Conv2d(c_in, c_out, k, stride, pad),
                       nn.GroupNorm(max(1, c_out // cfg.channels_per_group), c_out), nn.ReLU()]
            c_in = c_out
        self.trunk = nn.Sequential(*layers)
        self.heat = nn.Conv2d(c_in, cfg.keypoints, 1)
        # softmax temperature, learned; a peaked start gives the keypoint a gradient toward the
        # moving body (a near-uniform heatmap sits at the image centre whatever the frame shows)
        self.heat_gain = nn.Parameter(torch.tensor(float(cfg.heat_gain)))
        self.map = nn.Conv2d(c_in, cfg.map_channels, 1)
        self.cfg = cfg

    def forward(self, obs: torch.Tensor, with_spread: bool = False):
        """obs (B, 3, H, W) -> keypoints (B, 2K), map (B, Cm, g, g)[, heatmap spread (B, K)]."""
        f = self.trunk(obs)  # (B, Ct, s, s)
        p, spread = soft_argmax(self.heat_gain * self.heat(f), self.cfg.coord_scale)
        # the map head learns from the predictor's loss; the trunk only from the keypoint terms
        # (the rollout loss through the trunk kept the keypoint from finding the agent: measured)
        m = F.adaptive_avg_pool2d(self.map(f.detach()), self.cfg.map_size)  # (B, Cm, g, g)
        return (p.flatten(1), m, spread) if with_spread else (p.flatten(1), m)


def glimpse(m: torch.Tensor, p: torch.Tensor, side: int, span: float, scale: float) -> torch.Tensor:
    """Bilinear samples of the map m (B, Cm, g, g) on a side x side grid of half-width `span`
    around each keypoint p (B, 2K) -> (B, K * Cm * side^2). Zero outside the image."""
    B, K = p.shape[0], p.shape[1] // 2
    offs = torch.linspace(-span, span, side, dtype=p.dtype, device=p.device)
    oy, ox = torch.meshgrid(-offs, offs, indexing="ij")  # grid rows top to bottom
    centre = p.view(B, K, 1, 1, 2)
    pts = centre + torch.stack([ox, oy], dim=-1)  # (B, K, side, side, 2) in keypoint units
    grid = torch.stack([pts[..., 0], -pts[..., 1]], dim=-1) / scale  # grid_sample: x right, y down, [-1, 1]
    out = F.grid_sample(m, grid.view(B, K * side, side, 2), mode="bilinear", padding_mode="zeros",
                        align_corners=False)  # (B, Cm, K*side, side)
    return out.view(B, m.shape[1], K, side * side).transpose(1, 2).flatten(1)


class KeypointPredictor(nn.Module):
    """(z, a) -> z': the keypoints and velocity change, the map is carried."""

    def __init__(self, cfg: KeypointConfig, cond_dim: int | None = None, dp_scale: float | None = None,
                 glimpse_span: float | None = None, glimpse_side: int | None = None, hidden: int | None = None,
                 depth: int | None = None, substeps: int = 1):
        """Defaults from cfg (the low level); the high level (hwm.maze.highlevel) overrides the
        conditioning (a macro-action), the motion scale, the glimpse and the MLP size."""
        super().__init__()
        self.cfg = cfg
        self.span = cfg.glimpse_span if glimpse_span is None else glimpse_span
        self.side = cfg.glimpse if glimpse_side is None else glimpse_side
        self.dp_scale = cfg.dp_scale if dp_scale is None else dp_scale
        # the move is integrated in `substeps` pieces, each seeing the map where the keypoint is then,
        # so a long move stops at a wall it meets on the way (one MLP call cannot see that far)
        self.substeps = max(1, int(substeps))
        cond = cfg.action_dim if cond_dim is None else cond_dim
        width, depth = hidden or cfg.hidden, depth or cfg.depth
        d_in = 2 * cfg.keypoints + cfg.proprio_dim + cond + cfg.keypoints * cfg.map_channels * self.side**2
        layers: list[nn.Module] = []
        for _ in range(depth):
            layers += [nn.Linear(d_in, width), nn.ReLU()]
            d_in = width
        layers.append(nn.Linear(d_in, 2 * cfg.keypoints + cfg.proprio_dim))
        self.net = nn.Sequential(*layers)
        nn.init.zeros_(self.net[-1].weight)  # starts as "nothing moves"
        nn.init.zeros_(self.net[-1].bias)

    def split(self, z: torch.Tensor):
        c = self.cfg
        k2, P = 2 * c.keypoints, c.proprio_dim
        return z[:, :k2], z[:, k2:k2 + P], z[:, k2 + P:]

    def forward(self, z: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        c = self.cfg
        p, v, m_flat = self.split(z)
        m = m_flat.view(-1, c.map_channels, c.map_size, c.map_size)
        k2, S = 2 * c.keypoints, self.substeps
        for _ in range(S):
            g = glimpse(m, p, self.side, self.span, c.coord_scale)
            out = self.net(torch.cat([p / c.coord_scale, v, cond, g], dim=1))
            p, v = p + (self.dp_scale / S) * out[:, :k2], v + out[:, k2:] / S
        return torch.cat([p, v, m_flat], dim=1)


class KeypointWM(nn.Module, Normalization):
    """Same interface as hwm.maze.pldm.PLDM over the flat keypoint state."""

    def __init__(self, cfg: KeypointConfig, stats: dict | None = None):
        super().__init__()
        self.cfg = cfg
        self.encoder = KeypointEncoder(cfg)
        self.predictor = KeypointPredictor(cfg)
        self.stats = {k: [float(v) for v in vals] for k, vals in (stats or default_stats()).items()}

    @property
    def obs_channels(self) -> int:
        return self.cfg.latent_channels

    def encode(self, obs: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """obs (B, 3, H, W) normalised, proprio (B, P) normalised -> z (B, state_dim)."""
        p, m = self.encoder(obs)
        return torch.cat([p, proprio.to(p.dtype), m.flatten(1)], dim=1)

    def predict(self, z: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.predictor(z, action)

    def rollout(self, z0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """z0 (B, D), actions (B, T, A) -> z_1..z_T (B, T, D)."""
        return autoregressive(self.predict, z0, actions)


def least_squares_residual(x: torch.Tensor, y: torch.Tensor, ridge: float = 1e-4) -> torch.Tensor:
    """Fraction of y's variance an affine fit from x leaves unexplained (closed form, differentiable;
    x (N, dx), y (N, dy)). A head solved per batch has no lag behind the encoder, as a learned one has."""
    x1 = torch.cat([x, torch.ones_like(x[:, :1])], dim=1)
    eye = torch.eye(x1.shape[1], dtype=x.dtype, device=x.device)
    w = torch.linalg.solve(x1.T @ x1 + ridge * len(x1) * eye, x1.T @ y)
    return (x1 @ w - y).pow(2).mean() / y.var().clamp_min(1e-8)


def keypoint_loss(model: KeypointWM, obs: torch.Tensor, vel: torch.Tensor, action: torch.Tensor,
                  roll_coeff: float = 1.0, proprio_coeff: float = 1.0, idm_coeff: float = 1.0,
                  spread_coeff: float = 0.0, idm_found: float = 0.0) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """obs (B, T, 3, H, W), vel (B, T, P), action (B, T-1, A), normalised. Self-supervised: pixels
    and velocity only.

    idm:     the encoder's term. An affine map must read the velocity summed since frame 1 from
             the keypoints' displacement since frame 1 (fraction of variance unexplained): a
             keypoint that does not follow the moving body explains none of it (1); one that
             does explains almost all (the position integrates the velocity: an affine fit of
             the true displacement leaves < 1%). One step moves the body a fraction of a pixel,
             too little to find it by; the window moves it several cells.
    spread:  the heatmaps' spatial variance (units^2). Displacement alone is satisfied by a
             nearly uniform heatmap with a small bump on the body (the keypoint then moves by a
             fraction of the body's motion, at the wrong place); concentrating the heatmap puts
             the keypoint on the body. Only once the idm term has found the body: with
             ``idm_found`` > 0 its weight is scaled by (1 - idm / idm_found)+ of the same batch,
             so it is off while the keypoint does not follow the body (a heatmap concentrated
             before that locks onto a static spot for good; on a time schedule alone it did so
             for 2 of 4 training seeds: docs/experiments.md, 2026-12-16 night).
    roll:    autoregressive rollout from frame 1 on the detached keypoints; keypoint MSE to frames
             2..T. Through the keypoints it would pull them toward "nothing moves", the trivially
             predictable latent. The map head keeps its gradient: the map is only ever an input
             (never a target), so the rollout loss teaches it what the predictor needs, where the
             walls are. (Detached too, it got no gradient, weight decay left it constant, and both
             levels planned through walls: docs/experiments.md, 2026-12-16 evening.)
    proprio: the rollout's velocity MSE.
    """
    B, T = obs.shape[:2]
    K2, P = model.obs_channels, model.cfg.proprio_dim
    p, m, spread = model.encoder(obs.flatten(0, 1), with_spread=True)
    z = torch.cat([p, vel.flatten(0, 1).to(p.dtype), m.flatten(1)], dim=1).unflatten(0, (B, T))  # (B, T, D)
    z_in = torch.cat([z[..., :K2].detach(), z[..., K2:K2 + P], z[..., K2 + P:]], dim=-1)  # map: not detached
    z_hat = model.rollout(z_in[:, 0], action)  # (B, T-1, D)
    terms = {
        "roll": F.mse_loss(z_hat[:, :, :K2], z_in[:, 1:, :K2]),
        "proprio": F.mse_loss(z_hat[:, :, K2:K2 + P], z_in[:, 1:, K2:K2 + P]),
    }
    disp = (z[:, 1:, :K2] - z[:, :1, :K2]).flatten(0, 1) / model.cfg.dp_scale  # (B*(T-1), 2K)
    travel = torch.cumsum(0.5 * (vel[:, 1:] + vel[:, :-1]), dim=1).flatten(0, 1)  # (B*(T-1), P)
    terms["idm"] = least_squares_residual(disp, travel)
    terms["spread"] = spread.mean()
    if idm_found > 0:
        spread_coeff = spread_coeff * float((1 - terms["idm"].detach() / idm_found).clamp(0, 1))
    total = (roll_coeff * terms["roll"] + proprio_coeff * terms["proprio"] + idm_coeff * terms["idm"]
             + spread_coeff * terms["spread"])
    return total, {k: v.detach() for k, v in terms.items()}


def spread_schedule(step: int, start: int, ramp: int, coeff: float) -> float:
    """0 before `start`, then linear to `coeff` over `ramp` steps."""
    return coeff * min(1.0, max(0.0, (step - start) / max(1, ramp)))


def save_keypoint(path, model: KeypointWM, meta: dict | None = None) -> None:
    arrays = state_arrays(model, "w/")
    arrays["config_json"] = np.array(model.cfg.to_json())
    arrays["stats_json"] = np.array(json.dumps(model.stats, sort_keys=True))
    arrays["meta_json"] = np.array(json.dumps(meta or {}, sort_keys=True))
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def keypoint_from_arrays(arrays: dict) -> tuple[KeypointWM, dict]:
    cfg = KeypointConfig.from_dict(json.loads(str(arrays["config_json"])))
    model = KeypointWM(cfg, stats=json.loads(str(arrays["stats_json"])))
    load_state_arrays(model, arrays, "w/")
    return model.eval(), json.loads(str(arrays["meta_json"]))
