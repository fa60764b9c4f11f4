"""Training the maze's high level (macro-action encoder A_psi + predictor F^(2)) over the frozen
low-level latent: the recipe `train_hwm` runs (its params: hwm.maze.recipes.HighLevelTraining).

    model, metrics, report = train_highlevel(p, low, shards, held_shard, seed, device, scratch)
"""
from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from hwm.maze import diagnostics as diag
from hwm.maze import highlevel as hl
from hwm.maze.recipes import HighLevelTraining
from hwm.models.common import count_params
from hwm.training import OptimConfig, WindowStream, train_loop


def weights_digest(model: torch.nn.Module) -> str:
    """sha256 of a model's state: the frozen low level must leave high-level training unchanged."""
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().numpy().tobytes())
    return h.hexdigest()


def highlevel_config(p: HighLevelTraining, low):
    """The HWM config over this low level: the keypoint high level, or the conv one over the paper's
    latent (kernel 5) or the CPU latent (kernel 3)."""
    common = dict(chunk_len=p.stride, macro_dim=p.macro_dim, action_mode=p.action_mode,
                  variable_spacing=p.variable_spacing)
    if getattr(low.cfg, "kind", "") == "keypoint":
        return hl.keypoint_config(low.cfg, substeps=p.substeps, glimpse=p.glimpse, glimpse_span=p.glimpse_span, **common)
    paper_latent = low.cfg.latent_size >= 32
    make_cfg = hl.config_for if paper_latent else hl.cpu_config
    return make_cfg(low.cfg, kernel=p.kernel or (5 if paper_latent else 3), **common)


def train_highlevel(p: HighLevelTraining, low, shards: list[Path], held_shard: Path, seed: int, device: str,
                    scratch: Path, progress: Callable = lambda f, m="": None, log: Callable = print):
    """-> (model on cpu, with its macro-action bounds set; metrics {name: array}; report dict).
    Checkpoints into `scratch` (a killed job resumes); raises if the low level's weights change."""
    low.requires_grad_(False)
    digest_before = weights_digest(low)
    cfg = highlevel_config(p, low)
    model = hl.HWM(cfg).to(device)
    C, P = low.obs_channels, low.cfg.proprio_dim
    window = p.stride * p.n_waypoints + 1
    stream = WindowStream(shards, window, p.batch_size, seed, p.shards_in_memory, keys=("obs", "qvel", "action"))

    def waypoint_batch(step: int, rng_tag: int = 0):
        """-> z waypoints (B, N+1, C+P, h, w), chunks (B, N, stride, A), mask (B, N, stride)."""
        spacing = None
        if p.variable_spacing:
            rng = np.random.default_rng([seed % (2**63), 11, rng_tag, step])
            spacing = rng.integers(p.min_stride, p.stride + 1, (p.batch_size, p.n_waypoints))
        return hl.waypoint_batch(stream.batch(step), low, p.n_waypoints, p.stride, spacing, device)

    def step_loss(step: int):
        z, chunks, mask = waypoint_batch(step)
        codes = model.macro_actions(chunks, mask)  # (B, N, code_dim)
        z_hat = model.rollout(z[:, 0], codes)  # (B, N, C+P, h, w)
        terms = {"obs": F.mse_loss(z_hat[:, :, :C], z[:, 1:, :C]),  # the velocity follows the C observation entries
                 "proprio": F.mse_loss(z_hat[:, :, C:C + P], z[:, 1:, C:C + P])}
        loss = p.obs_coeff * terms["obs"] + p.proprio_coeff * terms["proprio"]
        return loss, {k: v.detach() for k, v in terms.items()}

    opt_cfg = OptimConfig(lr=p.lr, weight_decay=p.weight_decay, warmup_frac=p.warmup_frac,
                          final_lr_frac=p.final_lr_frac, steps=p.steps)
    log(f"HWM: {count_params(model)} params ({p.action_mode}), window {window}")
    t0 = time.perf_counter()
    model.train()
    metrics = train_loop(step_loss, {"model": model}, list(model.parameters()), opt_cfg,
                         ckpt_path=scratch / "checkpoint.npz", ckpt_every=p.ckpt_every,
                         progress=lambda f, m="": progress(0.85 * f, m), log=log, device=device)
    train_s = time.perf_counter() - t0
    model.eval()
    progress(0.85, "macro-action bounds")
    with torch.no_grad():
        codes = torch.cat([model.macro_actions(*waypoint_batch(s, rng_tag=1)[1:]).flatten(0, 1)
                           for s in range(p.bounds_batches)]).cpu().numpy()  # (n, code_dim)
    bounds = set_macro_bounds(model, codes, p.bounds_percentiles)
    progress(0.9, "diagnostics")
    model_cpu, low_cpu = model.to("cpu"), low.to("cpu")
    versus = _versus_lowlevel(p, low_cpu, model_cpu, held_shard, seed)
    if weights_digest(low) != digest_before:
        raise RuntimeError("low-level weights changed during high-level training")
    report = {
        "params": count_params(model),
        "config": json.loads(cfg.to_json()),
        "train_seconds": train_s,
        "final": {k: float(np.mean(v[-max(1, p.steps // 20):])) for k, v in metrics.items() if k not in ("step", "lr", "step_s")},
        "macro_bounds": bounds,
        "highlevel_vs_lowlevel": versus,
        "lowlevel_digest": digest_before,
        "lowlevel_unchanged": True,
    }
    return model_cpu, metrics, report


def set_macro_bounds(model, codes: np.ndarray, percentiles: tuple) -> dict:
    """Set the model's per-dimension macro-action range (the planner's box) to the `percentiles` of
    training codes (n, code_dim); -> the bounds and the fraction of codes inside them."""
    # 'lower' / 'higher' order statistics: the range provably holds >= 96% of the codes per dim
    lo = np.percentile(codes, percentiles[0], axis=0, method="lower")
    hi = np.percentile(codes, percentiles[1], axis=0, method="higher")
    model.code_low.copy_(torch.from_numpy(lo.astype(np.float32)))
    model.code_high.copy_(torch.from_numpy(hi.astype(np.float32)))
    inside = (codes >= lo) & (codes <= hi)
    return {"low": lo.tolist(), "high": hi.tolist(), "fraction_inside_all_dims": float(np.mean(np.all(inside, axis=1))),
            "fraction_inside_per_dim": np.mean(inside, axis=0).tolist(), "n_codes": int(len(codes))}


def _versus_lowlevel(p: HighLevelTraining, low, model, held_shard: Path, seed: int) -> dict:
    """m high-level steps against m * stride low-level steps on 64 held-out episodes (§5.2)."""
    with np.load(held_shard, allow_pickle=False) as d:
        ep = {k: d[k][:64] for k in ("obs", "qvel", "action")}
    E, T1 = ep["qvel"].shape[:2]
    z_ep = diag.encode_frames(low, ep["obs"].reshape(E * T1, *ep["obs"].shape[2:]), ep["qvel"].reshape(E * T1, 2))
    actions = low.normalize_action(torch.from_numpy(ep["action"]))
    n_wp = min(p.n_waypoints, (T1 - 1) // p.stride)
    return diag.highlevel_vs_lowlevel(low, model, z_ep.unflatten(0, (E, T1)), actions, p.stride, n_wp,
                                      n_starts=p.diag_starts, seed=seed % (2**31))
