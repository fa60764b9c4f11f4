"""Training the maze's low level (encoder + predictor) and checking its latent is plannable: the
recipe `train_pldm` runs (its params: hwm.maze.recipes.LowLevelTraining).

Phase 1 is the PLDM objective (encoder + predictor jointly; the keypoint arch: its own loss).
Phase 2 (`predictor_steps` > 0, conv archs, a CPU-profile addition, not in the paper) freezes the
encoder and trains only the predictor on its rollout error relative to "the latent stays the
same": a short joint run leaves the predictor no better than that baseline (measured), which
makes planning blind.

    model, metrics, report = train_lowlevel(p, stats, shards, probe, walls_by_name, seed, device, scratch, render)
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from hwm.maze.diagnostics import lowlevel_diagnostics
from hwm.maze.pldm_objective import predictor_finetune_loss
from hwm.maze.recipes import LowLevelTraining
from hwm.models.common import count_params
from hwm.training import OptimConfig, WindowStream, train_loop


def train_lowlevel(p: LowLevelTraining, stats: dict, shards: list[Path], probe: list, walls_by_name, seed: int,
                   device: str, scratch: Path, render, progress: Callable = lambda f, m="": None,
                   log: Callable = print):
    """-> (model on cpu, metrics {name: array}, report: hwm.maze.diagnostics.lowlevel_diagnostics + the
    training's figures). probe: the held-out episodes' npz mappings; render: the frames' RenderSpec."""
    model, loss_fn = build_model(p, stats, seed, device)
    stream = WindowStream(shards, p.window, p.batch_size, seed, p.shards_in_memory, keys=("obs", "qvel", "action"))
    res = stream.batch(0)["obs"].shape[2]
    if res != model.cfg.image_size:
        raise ValueError(f"arch {p.arch!r} expects {model.cfg.image_size}x{model.cfg.image_size} frames, data has {res}")

    def batch_tensors(step: int):
        b = stream.batch(step)
        obs = model.normalize_obs(torch.from_numpy(b["obs"]).to(device))  # (B, L, 3, H, W)
        vel = model.normalize_vel(torch.from_numpy(b["qvel"]).to(device))  # (B, L, 2)
        act = model.normalize_action(torch.from_numpy(b["action"]).to(device))  # (B, L-1, 2)
        return obs, vel, act

    log(f"PLDM {p.arch}: encoder {count_params(model.encoder)} + predictor {count_params(model.predictor)} params, "
        f"{len(shards)} shards, {stream.steps_per_epoch()} steps/epoch")
    phase2 = p.predictor_steps if p.arch != "keypoint" else 0
    total = p.steps + phase2
    t0 = time.perf_counter()
    model.train()
    metrics = train_loop(lambda s: loss_fn(s, *batch_tensors(s)), {"model": model}, list(model.parameters()),
                         _optim(p, p.lr, p.steps), ckpt_path=scratch / "checkpoint.npz", ckpt_every=p.ckpt_every,
                         progress=lambda f, m="": progress(0.9 * f * p.steps / total, m), log=log, device=device)
    frames_per_s = p.batch_size * p.window / float(np.median(metrics["step_s"]))
    if phase2 > 0:  # frozen encoder, predictor only (different batches: offset steps)
        log(f"phase 2: {phase2} predictor-only steps")
        model.encoder.requires_grad_(False)
        pred_metrics = train_loop(lambda s: predictor_finetune_loss(model, *batch_tensors(p.steps + s)),
                                  {"model": model}, list(model.predictor.parameters()), _optim(p, p.predictor_lr, phase2),
                                  ckpt_path=scratch / "checkpoint_predictor.npz", ckpt_every=p.ckpt_every,
                                  progress=lambda f, m="": progress(0.9 * (p.steps + f * phase2) / total, m),
                                  log=log, device=device)
        metrics.update({f"predictor/{k}": v for k, v in pred_metrics.items()})
    train_s = time.perf_counter() - t0
    model.eval()
    progress(0.9, "diagnostics")
    model_cpu = model.to("cpu").to(memory_format=torch.contiguous_format)
    report = lowlevel_diagnostics(model_cpu, probe, p, walls_by_name, seed, render)
    report.update({
        "params": {"encoder": count_params(model.encoder), "predictor": count_params(model.predictor)},
        "config": json.loads(model.cfg.to_json()),
        "train_seconds": train_s,
        "frames_per_s": frames_per_s,
        "final": {k: float(np.mean(v[-max(1, len(v) // 20):])) for k, v in metrics.items()
                  if k.split("/")[-1] not in ("step", "lr", "step_s")},
    })
    return model_cpu, metrics, report


def _optim(p: LowLevelTraining, lr: float, steps: int) -> OptimConfig:
    return OptimConfig(lr=lr, weight_decay=p.weight_decay, warmup_frac=p.warmup_frac, final_lr_frac=p.final_lr_frac,
                       steps=steps)


def build_model(p: LowLevelTraining, stats: dict, seed: int, device: str):
    """-> (model on device, loss_fn(step, obs, vel, act) -> (loss, terms)) for the chosen arch."""
    from hwm.maze.pldm import CONFIGS, PLDM
    from hwm.maze.pldm_objective import FixedInverseDynamicsHead, PLDMLossConfig, pldm_loss

    norm = {k: stats[k] for k in ("obs_mean", "obs_std", "action_mean", "action_std", "vel_mean", "vel_std")}
    if p.arch == "keypoint":
        from hwm.maze.keypoint import KeypointWM, keypoint_loss, maze_config, spread_schedule

        cfg = maze_config()
        cfg.hidden, cfg.depth = p.pred_hidden or cfg.hidden, p.pred_depth or cfg.depth
        model = KeypointWM(cfg, stats=norm).to(device)
        return model, lambda step, obs, vel, act: keypoint_loss(
            model, obs, vel, act, spread_coeff=spread_schedule(step, p.spread_start, p.spread_ramp, p.spread_coeff),
            idm_found=p.spread_idm_found)
    if p.arch not in CONFIGS:
        raise ValueError(f"arch must be 'keypoint' or one of {sorted(CONFIGS)}, got {p.arch!r}")
    cfg = CONFIGS[p.arch]()
    if p.latent_channels:
        layers = list(cfg.encoder_layers)
        layers[-1] = (p.latent_channels,) + tuple(layers[-1][1:])
        cfg.encoder_layers = tuple(layers)
    if p.latent_blur >= 0:
        cfg.latent_blur = p.latent_blur
    model = PLDM(cfg, stats=norm).to(device)
    if p.channels_last:
        model.to(memory_format=torch.channels_last)
    idm_head = FixedInverseDynamicsHead(cfg.latent_channels, cfg.action_dim, seed=seed % (2**31)).to(device)
    loss_cfg = PLDMLossConfig(gamma_roll=p.gamma_roll, gamma_tf=p.gamma_tf, std_coeff=p.std_coeff,
                              cov_coeff=p.cov_coeff, std_time_coeff=p.std_time_coeff, idm_coeff=p.idm_coeff,
                              proprio_coeff=p.proprio_coeff, distance=p.distance)
    return model, lambda step, obs, vel, act: pldm_loss(model, obs, vel, act, loss_cfg, idm_head)
