"""The HWM high level every pixel family shares (paper §2.2): a macro-action encoder A_psi over the
primitive chunk between two waypoints and a predictor F2 over the frozen low level's state,
trained on random segments of N waypoints with variable spacing. Imports no family.

    A_psi: chunk (B, max_gap, A) zero-padded + validity mask (B, max_gap) -> MLP -> LayerNorm -> (B, macro_dim)
    F2:    z (B, D), macro-action (B, macro_dim) -> z + MLP(z, l)

    model, metrics, report = train_macro(model, z, action, z_val, action_val, recipe, seed, scratch, score)
"""
from __future__ import annotations

import time
from pathlib import Path
from types import SimpleNamespace
from typing import Callable

import numpy as np
import torch
import torch.nn as nn

from hwm.models.common import MacroActionEncoder, autoregressive, count_params
from hwm.models.keypoints import Predictor
from hwm.training import OptimConfig, train_loop


class MacroWM(nn.Module):
    """cfg: state_dim and action_dim of the low level, waypoints, min_gap, max_gap, macro_dim,
    encoder_hidden, hidden, depth (each family's high-level config has these fields)."""

    def __init__(self, cfg, state_dim: int, action_dim: int):
        super().__init__()
        self.cfg = cfg
        # the chunk between two waypoints, zero-padded to max_gap, and its validity mask (variable spacing)
        self.action_encoder = MacroActionEncoder(cfg.max_gap * (action_dim + 1), cfg.encoder_hidden,
                                                 max(16, cfg.macro_dim), cfg.macro_dim)
        # LayerNorm over a d-dimensional code leaves d - 2 degrees of freedom (zero mean, unit variance):
        # 2 of Push-T's 4 (docs/experiments.md, stop 37); "none" keeps the MLP's output as it is
        code_norm = getattr(cfg, "code_norm", "layernorm")
        if code_norm not in ("layernorm", "none"):
            raise ValueError(f"code_norm must be 'layernorm' or 'none', got {code_norm!r}")
        if code_norm == "none":
            self.action_encoder.norm = nn.Identity()
        self.predictor = Predictor(SimpleNamespace(state_dim=state_dim, hidden=cfg.hidden, depth=cfg.depth),
                                   cond_dim=cfg.macro_dim)
        # per-dimension percentiles of training macro-actions: the planner's box (train_macro sets them)
        self.register_buffer("code_low", torch.full((cfg.macro_dim,), -float("inf")))
        self.register_buffer("code_high", torch.full((cfg.macro_dim,), float("inf")))

    def macro_actions(self, chunks: torch.Tensor, mask: torch.Tensor, starts: torch.Tensor | None = None) -> torch.Tensor:
        """chunks (B, N, max_gap, A) zero-padded, mask (B, N, max_gap) -> (B, N, macro_dim); starts
        (B, N, D): the state each chunk starts from (a family may read its chunks in that state's frame)."""
        B, N = chunks.shape[:2]
        flat = torch.cat([chunks.reshape(B * N, -1), mask.reshape(B * N, -1).to(chunks.dtype)], dim=1)
        return self.action_encoder(flat).reshape(B, N, -1)

    def rollout(self, z0: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
        """z0 (B, D), codes (B, N, macro_dim) -> the predicted waypoints (B, N, D)."""
        return autoregressive(self.predictor, z0, codes)


def waypoint_windows(z: torch.Tensor, action: torch.Tensor, cfg, batch: int,
                     rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Random segments of the encoded episodes z (E, T+1, D), action (E, T, A) -> waypoint latents
    (B, N, D), the chunks between consecutive waypoints (B, N-1, max_gap, A) and their mask."""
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


def high_level_loss(model: MacroWM, zw: torch.Tensor, chunks: torch.Tensor, mask: torch.Tensor):
    """Teacher forcing (the paper's gamma_tf = 1) plus the rollout over all macro-steps."""
    codes = _codes(model, zw, chunks, mask)  # (B, N-1, macro_dim)
    B, n = codes.shape[:2]
    tf = model.predictor(zw[:, :-1].reshape(B * n, -1), codes.reshape(B * n, -1)).view(B, n, -1)
    roll = model.rollout(zw[:, 0], codes)
    terms = {"tf": ((tf - zw[:, 1:]) ** 2).mean(), "roll": ((roll - zw[:, 1:]) ** 2).mean(),
             "copy": ((zw[:, :1] - zw[:, 1:]) ** 2).mean()}
    return terms["tf"] + terms["roll"], {k: v.detach() for k, v in terms.items()}


def _codes(model: MacroWM, zw: torch.Tensor, chunks: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return model.macro_actions(chunks, mask, zw[:, :-1])


def train_macro(model: MacroWM, z: torch.Tensor, action: torch.Tensor, z_val: torch.Tensor, action_val: torch.Tensor,
                p, seed: int, scratch: Path, score: Callable[[torch.Tensor, torch.Tensor], dict],
                progress: Callable = lambda f, m="": None, log: Callable = print):
    """Train on encoded episodes (z (E, T+1, D), action (E, T, A)); then set the planner's box (the
    recipe's `bounds_percentiles` of training macro-actions) and score held-out waypoint predictions
    (score(pred (B, N-1, D), waypoints (B, N, D)) -> dict). p: steps, batch_size, lr, weight_decay,
    ckpt_every, bounds_percentiles. -> (model, metrics, report)."""
    cfg = model.cfg
    log(f"high level: A_psi {count_params(model.action_encoder)} + F2 {count_params(model.predictor)} params "
        f"over {z.shape[0] * z.shape[1]} encoded frames")

    def step_loss(step: int):
        rng = np.random.default_rng([seed % 2**63, 3, step])
        return high_level_loss(model, *waypoint_windows(z, action, cfg, p.batch_size, rng))

    t0 = time.perf_counter()
    metrics = train_loop(step_loss, {"model": model}, list(model.parameters()),
                         OptimConfig(lr=p.lr, weight_decay=p.weight_decay, warmup_frac=0.05, steps=p.steps),
                         ckpt_path=scratch / "checkpoint.npz", ckpt_every=p.ckpt_every,
                         progress=lambda f, m="": progress(0.95 * f, m), log=log)
    train_s = time.perf_counter() - t0
    model.eval()
    with torch.no_grad():  # the planner's box: where training macro-actions lie
        codes = torch.cat([_codes(model, *waypoint_windows(z, action, cfg, 1024, np.random.default_rng([seed % 2**63, 4, i])))
                           for i in range(8)]).reshape(-1, cfg.macro_dim).numpy()
        lo, hi = np.percentile(codes, p.bounds_percentiles, axis=0)
        model.code_low.copy_(torch.as_tensor(lo, dtype=torch.float32))
        model.code_high.copy_(torch.as_tensor(hi, dtype=torch.float32))
        zw, chunks, mask = waypoint_windows(z_val, action_val, cfg, 512, np.random.default_rng(0))
        prediction = score(model.rollout(zw[:, 0], _codes(model, zw, chunks, mask)), zw)
    report = {"prediction": prediction, "code_low": lo.tolist(), "code_high": hi.tolist(), "train_seconds": train_s,
              "threads": torch.get_num_threads(),
              "params": {"action_encoder": count_params(model.action_encoder), "predictor": count_params(model.predictor)}}
    return model, metrics, report
