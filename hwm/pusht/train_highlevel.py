"""Training Push-T's high level (hwm.pusht.highlevel: macro-action encoder A_psi + predictor F2)
over the frozen low level's latent, on random segments of N waypoints: the recipe
`pusht_train_hwm` runs (its params: hwm.pusht.recipes.HighLevelTraining).

    model, metrics, report = train_highlevel(p, low, train, val, seed, scratch)
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import torch

from hwm.models.macro import train_macro
from hwm.pusht import highlevel as hl
from hwm.pusht.recipes import HighLevelTraining
from hwm.pusht.training import encode_episodes, highlevel_vs_lowlevel, rollout_vs_copy


def train_highlevel(p: HighLevelTraining, low, train: dict, val: dict, seed: int, scratch: Path,
                    progress: Callable = lambda f, m="": None, log: Callable = print):
    """low: the frozen PushTWM; train, val: hwm.pusht.training.load_episodes dicts -> (model with its
    planner's box set, metrics {name: array}, report: held-out waypoint error beside "nothing moves",
    and beside the low level's rollout to the same frames, in table units: `vs_low_level`)."""
    low.requires_grad_(False)
    cfg = hl.PushTHighConfig(low_json=low.cfg.to_json(), waypoints=p.waypoints, min_gap=p.min_gap, max_gap=p.max_gap,
                             macro_dim=p.macro_dim, code_norm=p.code_norm, hidden=p.hidden, depth=p.depth,
                             frame=p.frame if low.cfg.encoder == "pose" else "table")
    z = encode_episodes(low, train["obs"], train["qpos"], train["qvel"])
    z_val = encode_episodes(low, val["obs"], val["qpos"], val["qvel"])
    model, metrics, report = train_macro(hl.PushTHWM(cfg), z, torch.from_numpy(train["action"]), z_val,
                                         torch.from_numpy(val["action"]), p, seed, scratch,
                                         lambda pred, zw: rollout_vs_copy(pred, zw, low.cfg.block_dims), progress, log)
    report["config"] = json.loads(cfg.to_json())
    report["vs_low_level"] = highlevel_vs_lowlevel(low, model, z_val, torch.from_numpy(val["action"]))
    return model, metrics, report
