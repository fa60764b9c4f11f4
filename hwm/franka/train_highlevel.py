"""Training the Franka high level (hwm.franka.highlevel) over the frozen low level's latent: the
recipe `franka_train_hwm` runs (hwm.franka.recipes.HighLevelTraining), the families' shared
training (hwm.models.macro.train_macro).

    model, metrics, report = train_highlevel(p, low, train, val, seed, scratch)
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import torch

from hwm.franka.highlevel import FrankaHighConfig, FrankaHWM
from hwm.franka.recipes import HighLevelTraining
from hwm.franka.train_lowlevel import encode_play
from hwm.models.macro import train_macro


def waypoint_error(pred: torch.Tensor, zw: torch.Tensor, k2: int) -> dict:
    """The keypoints' MSE after 1..N-1 macro-steps beside "nothing moves", and the arm's own."""
    err, copy = (pred - zw[:, 1:]) ** 2, (zw[:, :1] - zw[:, 1:]) ** 2
    per = lambda e: [round(float(v), 6) for v in e.mean(dim=(0, 2))]  # noqa: E731
    return {"model": per(err[..., :k2]), "copy": per(copy[..., :k2]), "proprio_model": per(err[..., k2:]),
            "proprio_copy": per(copy[..., k2:]), "ratio": round(float(err[..., :k2].mean() / copy[..., :k2].mean()), 4)}


def train_highlevel(p: HighLevelTraining, low, train: dict, val: dict, seed: int, scratch: Path,
                    progress: Callable = lambda f, m="": None, log: Callable = print):
    """low: the frozen FrankaWM; train, val: hwm.franka.train_lowlevel.load_play dicts."""
    low.requires_grad_(False)
    cfg = FrankaHighConfig(low_json=low.cfg.to_json(), waypoints=p.waypoints, min_gap=p.min_gap, max_gap=p.max_gap,
                           macro_dim=p.macro_dim, hidden=p.hidden, depth=p.depth, action_mode=p.action_mode)
    k2 = 2 * low.cfg.keypoints
    model, metrics, report = train_macro(FrankaHWM(cfg), encode_play(low, train), torch.from_numpy(train["action"]),
                                         encode_play(low, val), torch.from_numpy(val["action"]), p, seed, scratch,
                                         lambda pred, zw: waypoint_error(pred, zw, k2), progress, log)
    report["config"] = json.loads(cfg.to_json())
    return model, metrics, report
