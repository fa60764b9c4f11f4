"""The HWM high level for Push-T, over the frozen low level's state (hwm.pusht.wm).

Paper (appendix, Push-T): training segments of 25-70 steps, N = 5 waypoints each, macro-actions
of dimension 4 from an action encoder over the primitive chunk between two waypoints. Here:

    A_psi: chunk (B, max_gap, 2) zero-padded + validity mask (B, max_gap) -> MLP -> LayerNorm -> (B, 4)
           (hwm.models.common.MacroActionEncoder, the maze's A_psi, with variable spacing)
    F2:    z (B, D), macro-action (B, 4) -> z + MLP(z, l)   (the low level's predictor shape, wider)

Waypoint gaps are drawn uniformly in [min_gap, max_gap] env steps (4 gaps of 5-17: segments of
20-68 steps, the paper's 25-70).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch
import torch.nn as nn

from hwm.models.common import MacroActionEncoder, autoregressive, load_model, save_model
from hwm.models.keypoints import Predictor
from hwm.pusht.wm import PushTWMConfig


@dataclass
class PushTHighConfig:
    low_json: str  # the low level's PushTWMConfig (the state space)
    waypoints: int = 5  # N waypoints per training segment (N - 1 macro-steps)
    min_gap: int = 5  # env steps between waypoints, at least
    max_gap: int = 17  # ... at most (A_psi's chunk length)
    macro_dim: int = 4  # the paper's Push-T macro-action dimension
    encoder_hidden: tuple = (128, 128)
    hidden: int = 512  # F2's MLP width (the paper scales the low level's ViT 25M -> 75M)
    depth: int = 3

    @property
    def low(self) -> PushTWMConfig:
        return PushTWMConfig.from_dict(json.loads(self.low_json))

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "PushTHighConfig":
        return cls(**{**d, "encoder_hidden": tuple(d["encoder_hidden"])})


class PushTHWM(nn.Module):
    def __init__(self, cfg: PushTHighConfig):
        super().__init__()
        self.cfg = cfg
        # the chunk between two waypoints, zero-padded to max_gap, and its validity mask (variable spacing)
        self.action_encoder = MacroActionEncoder(cfg.max_gap * 3, cfg.encoder_hidden, max(16, cfg.macro_dim), cfg.macro_dim)
        self.predictor = Predictor(replace(cfg.low, hidden=cfg.hidden, depth=cfg.depth), cond_dim=cfg.macro_dim)
        # per-dimension 2nd-98th percentile of training macro-actions: the planner's box
        self.register_buffer("code_low", torch.full((cfg.macro_dim,), -float("inf")))
        self.register_buffer("code_high", torch.full((cfg.macro_dim,), float("inf")))

    def macro_actions(self, chunks: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """chunks (B, N, max_gap, 2) zero-padded, mask (B, N, max_gap) -> (B, N, macro_dim)."""
        B, N = chunks.shape[:2]
        flat = torch.cat([chunks.reshape(B * N, -1), mask.reshape(B * N, -1).to(chunks.dtype)], dim=1)
        return self.action_encoder(flat).reshape(B, N, -1)

    def rollout(self, z0: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
        """z0 (B, D), codes (B, N, macro_dim) -> the predicted waypoints (B, N, D)."""
        return autoregressive(self.predictor, z0, codes)


def waypoint_windows(z: torch.Tensor, action: torch.Tensor, cfg: PushTHighConfig, batch: int,
                     rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Random segments of the encoded episodes z (E, T+1, D), action (E, T, 2) -> waypoint latents
    (B, N, D), the chunks between consecutive waypoints (B, N-1, max_gap, 2) and their mask."""
    E, T1 = z.shape[:2]
    n = cfg.waypoints - 1
    gaps = rng.integers(cfg.min_gap, cfg.max_gap + 1, (batch, n))
    length = gaps.sum(1)
    if length.max() >= T1:
        raise ValueError(f"episodes of {T1} frames are shorter than {n} gaps of up to {cfg.max_gap} steps")
    start = (rng.random(batch) * (T1 - length)).astype(int)
    t = np.concatenate([start[:, None], start[:, None] + np.cumsum(gaps, 1)], axis=1)  # (B, N)
    ep = torch.from_numpy(rng.integers(0, E, batch))
    steps = t[:, :-1, None] + np.arange(cfg.max_gap)[None, None]  # (B, N-1, max_gap)
    mask = torch.from_numpy(np.arange(cfg.max_gap)[None, None] < gaps[..., None]).float()
    chunks = action[ep[:, None, None], torch.from_numpy(np.minimum(steps, action.shape[1] - 1))] * mask[..., None]
    return z[ep[:, None], torch.from_numpy(t)], chunks, mask


def high_level_loss(model: PushTHWM, zw: torch.Tensor, chunks: torch.Tensor, mask: torch.Tensor):
    """Teacher forcing (the paper's gamma_tf = 1) plus the rollout over all macro-steps."""
    codes = model.macro_actions(chunks, mask)  # (B, N-1, 4)
    B, n = codes.shape[:2]
    tf = model.predictor(zw[:, :-1].reshape(B * n, -1), codes.reshape(B * n, -1)).view(B, n, -1)
    roll = model.rollout(zw[:, 0], codes)
    terms = {"tf": ((tf - zw[:, 1:]) ** 2).mean(), "roll": ((roll - zw[:, 1:]) ** 2).mean(),
             "copy": ((zw[:, :1] - zw[:, 1:]) ** 2).mean()}
    return terms["tf"] + terms["roll"], {k: v.detach() for k, v in terms.items()}


def save_pusht_hwm(path, model: PushTHWM, meta: dict | None = None) -> None:
    save_model(path, model, meta)  # code_low / code_high are buffers: saved with the weights


def load_pusht_hwm(path) -> tuple[PushTHWM, dict]:
    return load_model(path, lambda d: PushTHWM(PushTHighConfig.from_dict(d)))
