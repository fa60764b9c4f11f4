"""Training Push-T's high level (hwm.pusht.highlevel: macro-action encoder A_psi + predictor F2)
over the frozen low level's latent, on random segments of N waypoints: the recipe
`pusht_train_hwm` runs (its params: hwm.pusht.recipes.HighLevelTraining).

    model, metrics, report = train_highlevel(p, low, train, val, seed, scratch)
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from hwm.models.common import count_params
from hwm.pusht import highlevel as hl
from hwm.pusht.recipes import HighLevelTraining
from hwm.pusht.training import encode_episodes, rollout_vs_copy
from hwm.training import OptimConfig, train_loop


def train_highlevel(p: HighLevelTraining, low, train: dict, val: dict, seed: int, scratch: Path,
                    progress: Callable = lambda f, m="": None, log: Callable = print):
    """low: the frozen PushTWM; train, val: hwm.pusht.training.load_episodes dicts -> (model with its
    planner's box set, metrics {name: array}, report: held-out waypoint error beside "nothing moves")."""
    low.requires_grad_(False)
    cfg = hl.PushTHighConfig(low_json=low.cfg.to_json(), waypoints=p.waypoints, min_gap=p.min_gap, max_gap=p.max_gap,
                             macro_dim=p.macro_dim, hidden=p.hidden, depth=p.depth)
    model = hl.PushTHWM(cfg)
    z, action = encode_episodes(low, train["obs"], train["qpos"], train["qvel"]), torch.from_numpy(train["action"])
    log(f"Push-T high level: A_psi {count_params(model.action_encoder)} + F2 {count_params(model.predictor)} params "
        f"over {z.shape[0] * z.shape[1]} encoded frames")

    def step_loss(step: int):
        rng = np.random.default_rng([seed % 2**63, 3, step])
        return hl.high_level_loss(model, *hl.waypoint_windows(z, action, cfg, p.batch_size, rng))

    t0 = time.perf_counter()
    metrics = train_loop(step_loss, {"model": model}, list(model.parameters()),
                         OptimConfig(lr=p.lr, weight_decay=p.weight_decay, warmup_frac=0.05, steps=p.steps),
                         ckpt_path=scratch / "checkpoint.npz", ckpt_every=p.ckpt_every,
                         progress=lambda f, m="": progress(0.95 * f, m), log=log)
    train_s = time.perf_counter() - t0
    model.eval()
    with torch.no_grad():  # the planner's box: where training macro-actions lie
        codes = torch.cat([model.macro_actions(*hl.waypoint_windows(z, action, cfg, 1024,
                                                                    np.random.default_rng([seed % 2**63, 4, i]))[1:])
                           for i in range(8)]).reshape(-1, p.macro_dim).numpy()
        lo, hi = np.percentile(codes, p.bounds_percentiles, axis=0)
        model.code_low.copy_(torch.as_tensor(lo, dtype=torch.float32))
        model.code_high.copy_(torch.as_tensor(hi, dtype=torch.float32))
        z_val = encode_episodes(low, val["obs"], val["qpos"], val["qvel"])
        zw, chunks, mask = hl.waypoint_windows(z_val, torch.from_numpy(val["action"]), cfg, 512, np.random.default_rng(0))
        prediction = rollout_vs_copy(model.rollout(zw[:, 0], model.macro_actions(chunks, mask)), zw,
                                     low.cfg.block_dims)
    report = {"prediction": prediction,
              "code_low": lo.tolist(), "code_high": hi.tolist(), "train_seconds": train_s,
              "threads": torch.get_num_threads(), "config": json.loads(cfg.to_json()),
              "params": {"action_encoder": count_params(model.action_encoder), "predictor": count_params(model.predictor)}}
    return model, metrics, report
