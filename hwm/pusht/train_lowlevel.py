"""Training Push-T's low-level world model (hwm.pusht.wm) from pixels: the recipe `pusht_train_wm`
runs (its params: hwm.pusht.recipes.LowLevelTraining).

Phase 1 trains the encoder alone as an autoencoder (frames and the agent's position in, the frame
redrawn): `encoder: pose` reads the block's pose with a rigid-template decoder (hwm.pusht.pose),
`encoder: keypoints` K soft-argmax keypoints with a blob decoder (hwm.pusht.wm). Phase 2 freezes
it (DINO-WM freezes its encoder), encodes every training frame once and trains the predictor on
rollouts of `horizon` planned steps of `frameskip` env actions. Both phases checkpoint into
`scratch` and resume after a kill.

    model, metrics, report = train_lowlevel(p, train, val, seed, scratch)
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from hwm.models.common import count_params
from hwm.pusht import wm
from hwm.pusht.pose import pose_loss
from hwm.pusht.recipes import LowLevelTraining
from hwm.pusht.training import (encode_episodes, pose_probe, predictability_weights,
                                prediction_error)
from hwm.restarts import best_of_restarts, loss_score
from hwm.training import OptimConfig, action_box, predictor_batches, train_loop


def train_lowlevel(p: LowLevelTraining, train: dict, val: dict, seed: int, scratch: Path,
                   progress: Callable = lambda f, m="": None, log: Callable = print):
    """train, val: hwm.pusht.training.load_episodes dicts -> (model, metrics {name: array}, report:
    the block probe, the prediction error, the restarts, sizes and timings)."""
    S = train["obs"].shape[2]
    cfg = wm.PushTWMConfig(image_size=S, recon_size=min(32, S), keypoints=p.keypoints, blob_std=p.blob_std,
                           heat_gain=p.heat_gain, frameskip=p.frameskip, hidden=p.hidden, depth=p.depth,
                           encoder=p.encoder, predictor_frame=p.predictor_frame if p.encoder == "pose" else "table")
    frames = torch.from_numpy(train["obs"].reshape(-1, S, S, 3))
    qpos = torch.from_numpy(train["qpos"].reshape(-1, 5))
    total = p.ae_steps + p.pred_steps
    t0 = time.perf_counter()
    model, metrics, chosen, scores = _train_autoencoder(p, cfg, frames, qpos, seed, scratch,
                                                        lambda f, m="": progress(0.9 * f * p.ae_steps / total, m), log)
    log(f"Push-T WM: encoder {count_params(model.encoder)} + decoder {count_params(model.decoder)} + predictor "
        f"{count_params(model.predictor)} params, {len(frames)} training frames; restart {chosen} of "
        f"{[round(v, 4) for v in scores]}")
    model.encoder.requires_grad_(False)
    model.eval()
    z = encode_episodes(model, train["obs"], train["qpos"], train["qvel"])  # (E, T+1, D)
    action = torch.from_numpy(train["action"])
    batches = predictor_batches(z, action, p.horizon, p.frameskip, p.pred_batch, seed)
    pred_metrics = train_loop(lambda s: wm.rollout_loss(model, *batches(s)), {"model": model},
                              list(model.predictor.parameters()),
                              OptimConfig(lr=p.pred_lr, weight_decay=p.weight_decay, warmup_frac=0.05, steps=p.pred_steps),
                              ckpt_path=scratch / "predictor.npz", ckpt_every=p.ckpt_every,
                              progress=lambda f, m="": progress(0.9 * (p.ae_steps + f * p.pred_steps) / total,
                                                                "predictor " + m),
                              log=log)
    if p.encoder == "keypoints":  # the planning cost's weights (the pose's single weight stays 1)
        model.kp_weight.copy_(predictability_weights(model, z, action, p.frameskip))
    model.action_box.copy_(action_box(train["action"], p.action_quantile))
    train_s = time.perf_counter() - t0
    metrics.update({f"predictor/{k}": v for k, v in pred_metrics.items()})
    progress(0.9, "diagnostics")
    z_val = encode_episodes(model, val["obs"], val["qpos"], val["qvel"])
    report = {
        "probe": pose_probe(z[..., : cfg.block_dims], train["qpos"], z_val[..., : cfg.block_dims], val["qpos"]),
        "prediction": prediction_error(model, z_val, torch.from_numpy(val["action"]), p.horizon, p.frameskip),
        "keypoint_weights": [round(float(w), 4) for w in model.kp_weight],
        "action_box": model.action_box.tolist(),
        "encoder_restarts": {"chosen": chosen, "scores": [round(v, 6) for v in scores]},
        "params": {"encoder": count_params(model.encoder), "decoder": count_params(model.decoder),
                   "predictor": count_params(model.predictor)},
        "config": json.loads(cfg.to_json()),
        "train_seconds": train_s,
        "threads": torch.get_num_threads(),
        "final": {k: float(np.mean(v[-max(1, len(v) // 20):])) for k, v in metrics.items()
                  if k.split("/")[-1] not in ("step", "lr", "step_s")},
    }
    return model, metrics, report


def _train_autoencoder(p: LowLevelTraining, cfg, frames, qpos, seed: int, scratch: Path, progress, log):
    """Phase 1: the encoder and decoder on frames; the pose encoder as the best of `restarts`
    initialisations after `restart_steps`, by training loss (hwm.restarts.best_of_restarts). Every candidate
    checkpoints into `scratch` and resumes after a kill. -> (model, metrics, chosen, scores)."""
    restarts = p.restarts if p.encoder == "pose" else 1

    def make_model(r: int):
        torch.manual_seed((seed + 7919 * r) % 2**63)  # each candidate its own initialisation
        return wm.PushTWM(cfg)

    def loss(model, step: int):
        rng = np.random.default_rng([seed % 2**63, 1, step])
        i = torch.from_numpy(rng.integers(0, len(frames), p.ae_batch))
        if p.encoder == "pose":
            turn = torch.from_numpy(rng.uniform(0, 2 * np.pi, p.ae_batch)).float()
            pull = p.pull_coeff * max(0.0, 1.0 - step / max(1, p.pull_steps))
            return pose_loss(model, frames[i], qpos[i].float(), turn, fg_weight=p.fg_weight, eq_coeff=p.eq_coeff,
                             search=p.search, pull_coeff=pull)
        return wm.autoencoder_loss(model, frames[i], qpos[i], std_coeff=p.std_coeff, sep_coeff=p.sep_coeff,
                                   fg_weight=p.fg_weight, table_coeff=p.table_coeff)

    def train(model, r: int, stop):
        return train_loop(lambda step: loss(model, step), {"model": model},
                          list(model.encoder.parameters()) + list(model.decoder.parameters()),
                          OptimConfig(lr=p.ae_lr, weight_decay=p.weight_decay, warmup_frac=0.05, steps=p.ae_steps),
                          ckpt_path=scratch / f"autoencoder_{r}.npz", ckpt_every=p.ckpt_every, stop=stop,
                          progress=lambda f, m="": progress(f, f"encoder {r} {m}"), log=log)

    return best_of_restarts(make_model, train, restarts, min(p.restart_steps, p.ae_steps), loss_score(("recon", "eq")))
