"""Training the Franka low-level world model (hwm.franka.wm) from the play data's pixels and
the arm's proprioception: the recipe `franka_train_wm` runs (hwm.franka.recipes.LowLevelTraining).

Phase 1 trains the keypoint encoder alone as an autoencoder (frames and the hand's projected
position in, the frame redrawn at 32², pixels that differ from the data's median frame weighted
`fg_weight`: the cube is 3 px of a 64² frame); with `ae_restarts` > 1, the best of that many
initialisations by how well their keypoints read the cube (a linear probe on training episodes the
probe was not fit on) after `restart_steps`
(one training in five missed the cube: docs/experiments.md). Phase 2 freezes it, encodes every frame once and
trains the predictor on rollouts of `horizon` steps. Both phases checkpoint into `scratch`.

    model, metrics, report = train_lowlevel(p, train, val, seed, scratch)
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from hwm.franka.recipes import LowLevelTraining
from hwm.franka.wm import FrankaWM, FrankaWMConfig, Proprioception
from hwm.models.common import count_params
from hwm.models.keypoints import spread_terms
from hwm.restarts import best_of_restarts
from hwm.training import OptimConfig, action_box, predictor_batches, train_loop, windows

KEYS = ("obs", "qpos", "qvel", "action")


def load_play(paths) -> dict[str, np.ndarray]:
    """Concatenate `episodes.npz` shards, and add each frame's proprioception `prop` (E, T+1, 5)
    and the hand's image position `hand` (E, T+1, 2)."""
    parts = []
    for path in paths:
        with np.load(path, allow_pickle=False) as d:
            parts.append({k: d[k] for k in KEYS})
    if len({x["obs"].shape[1:] for x in parts}) != 1:
        raise ValueError("Franka shards of different episode lengths or resolutions; regenerate them with one setting")
    out = {k: np.concatenate([x[k] for x in parts]) for k in KEYS}
    E, T1 = out["qpos"].shape[:2]
    prop, hand = Proprioception()(out["qpos"].reshape(E * T1, -1))
    out["prop"], out["hand"] = prop.reshape(E, T1, -1), hand.reshape(E, T1, 2)
    return out


def median_frame(obs: np.ndarray, size: int, n: int = 2000, seed: int = 0) -> torch.Tensor:
    """The data's per-pixel median frame at size² (3, size, size): what does not move."""
    flat = obs.reshape(-1, *obs.shape[-3:])
    idx = np.random.default_rng(seed).choice(len(flat), min(n, len(flat)), replace=False)
    x = F.interpolate(torch.from_numpy(flat[np.sort(idx)]).permute(0, 3, 1, 2).float() / 255.0, size=(size, size), mode="area")
    return x.median(dim=0).values


def autoencoder_loss(model: FrankaWM, obs: torch.Tensor, hand: torch.Tensor, background: torch.Tensor,
                     std_coeff: float, sep_coeff: float, fg_weight: float) -> tuple[torch.Tensor, dict]:
    """obs (B, S, S, 3) uint8, hand (B, 2), background (3, s, s) -> (loss, terms): the redrawn frame's
    MSE, pixels off the median frame weighted `fg_weight`, + the keypoints' spread terms."""
    s = model.cfg.recon_size
    target = F.interpolate(obs.permute(0, 3, 1, 2).float() / 255.0, size=(s, s), mode="area")
    p = model.encoder(obs)
    moving = ((target - background).abs().amax(dim=1, keepdim=True) > 0.1).float()
    recon = ((1 + (fg_weight - 1) * moving) * (model.decoder(p, hand) - target) ** 2).mean()
    std, sep = spread_terms(p, 0.2, 0.1)
    return recon + std_coeff * std + sep_coeff * sep, {"recon": recon.detach(), "std": std.detach(), "sep": sep.detach()}


def rollout_loss(model: FrankaWM, z: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, dict]:
    """z (B, T+1, D) frozen latents, actions (B, T, 4 fs) -> the rollout's MSE, with the keypoints' and
    their "nothing moves" MSE beside it."""
    k2 = 2 * model.cfg.keypoints
    err = (model.rollout(z[:, 0], actions) - z[:, 1:]) ** 2
    copy = (z[:, :1] - z[:, 1:]) ** 2
    return err.mean(), {"keypoints": err[..., :k2].mean().detach(), "proprio": err[..., k2:].mean().detach(),
                        "copy_keypoints": copy[..., :k2].mean().detach()}


@torch.no_grad()
def encode_play(model: FrankaWM, data: dict, chunk: int = 1024) -> torch.Tensor:
    """-> z (E, T+1, D) of every frame."""
    E, T1 = data["obs"].shape[:2]
    o = torch.from_numpy(data["obs"].reshape(E * T1, *data["obs"].shape[2:]))
    q = torch.from_numpy(data["prop"].reshape(E * T1, -1))
    return torch.cat([model.encode(o[i:i + chunk], q[i:i + chunk]) for i in range(0, E * T1, chunk)]).view(E, T1, -1)


def object_probe(z_train: torch.Tensor, train: dict, z_val: torch.Tensor, val: dict, k2: int) -> dict:
    """A linear read-out of the cube's position and the drawer's opening from the keypoints, fit on
    training frames, scored on held-out ones (metres): how much of the objects the encoder sees."""
    def xy(z, d):
        x = np.c_[z[..., :k2].reshape(-1, k2).numpy(), np.ones(z.shape[0] * z.shape[1])]
        return x, np.c_[d["qpos"][..., 9:12].reshape(-1, 3), d["qpos"][..., 16].reshape(-1, 1)]
    x, y = xy(z_train, train)
    w = np.linalg.solve(x.T @ x + 1e-4 * np.eye(x.shape[1]), x.T @ y)
    xv, yv = xy(z_val, val)
    err = np.abs(xv @ w - yv)
    base = np.abs(yv - y.mean(0))  # the mean's error: a read-out must beat it
    return {"cube_m": float(np.linalg.norm(err[:, :3], axis=1).mean()), "cube_mean_m": float(np.linalg.norm(base[:, :3], axis=1).mean()),
            "drawer_m": float(err[:, 3].mean()), "drawer_mean_m": float(base[:, 3].mean())}


def cube_readout(model: FrankaWM, train: dict, episodes: int = 64) -> float:
    """The restarts' score: the object probe's cube error (metres), fit on the first `episodes` training
    episodes and scored on the next ones (the held-out play stays for the diagnostics)."""
    n = min(episodes, len(train["qpos"]) // 2)
    fit = {k: v[:n] for k, v in train.items()}
    score = {k: v[n:2 * n] for k, v in train.items()}
    model.eval()
    out = object_probe(encode_play(model, fit), fit, encode_play(model, score), score, 2 * model.cfg.keypoints)["cube_m"]
    model.train()
    return out


def prediction_error(model: FrankaWM, z: torch.Tensor, action: torch.Tensor, horizon: int, frameskip: int, n: int = 512) -> dict:
    """The keypoints' MSE after 1..horizon steps on held-out windows, beside "nothing moves"."""
    E, T1 = z.shape[:2]
    rng = np.random.default_rng(0)
    zz, aa = windows(z, action, rng.integers(0, T1 - frameskip * horizon, n), rng.integers(0, E, n), horizon, frameskip)
    k2 = 2 * model.cfg.keypoints
    with torch.no_grad():
        err = ((model.rollout(zz[:, 0], aa) - zz[:, 1:]) ** 2)[..., :k2].mean(dim=(0, 2))
    copy = ((zz[:, :1] - zz[:, 1:]) ** 2)[..., :k2].mean(dim=(0, 2))
    return {"model": [round(float(v), 6) for v in err], "copy": [round(float(v), 6) for v in copy],
            "ratio": round(float(err.sum() / copy.sum().clamp_min(1e-12)), 4)}


def train_lowlevel(p: LowLevelTraining, train: dict, val: dict, seed: int, scratch: Path,
                   progress: Callable = lambda f, m="": None, log: Callable = print):
    """train, val: load_play dicts -> (model, metrics {name: array}, report)."""
    S = train["obs"].shape[2]
    cfg = FrankaWMConfig(image_size=S, recon_size=min(32, S), keypoints=p.keypoints, blob_std=p.blob_std,
                         heat_gain=p.heat_gain, frameskip=p.frameskip, hidden=p.hidden, depth=p.depth,
                         proprio_weight=p.proprio_weight)
    frames = torch.from_numpy(train["obs"].reshape(-1, S, S, 3))
    hand = torch.from_numpy(train["hand"].reshape(-1, 2))
    background = median_frame(train["obs"], cfg.recon_size, seed=seed % 2**32)
    total = p.ae_steps + p.pred_steps
    t0 = time.perf_counter()

    def make_model(r: int) -> FrankaWM:
        torch.manual_seed((seed + 7919 * r) % 2**63)  # each candidate its own initialisation (r = 0: the seed's)
        return FrankaWM(cfg)

    def train_ae(model: FrankaWM, r: int, stop):
        def ae_loss(step: int):
            i = torch.from_numpy(np.random.default_rng([seed % 2**63, 1, step]).integers(0, len(frames), p.ae_batch))
            return autoencoder_loss(model, frames[i], hand[i], background, p.std_coeff, p.sep_coeff, p.fg_weight)
        return train_loop(ae_loss, {"model": model}, list(model.encoder.parameters()) + list(model.decoder.parameters()),
                          OptimConfig(lr=p.ae_lr, weight_decay=p.weight_decay, warmup_frac=0.05, steps=p.ae_steps),
                          ckpt_path=scratch / ("autoencoder.npz" if p.ae_restarts <= 1 else f"autoencoder_{r}.npz"),
                          ckpt_every=p.ckpt_every, stop=stop,
                          progress=lambda f, m="": progress(0.9 * f * p.ae_steps / total, f"encoder {r} " + m), log=log)

    model, metrics, chosen, scores = best_of_restarts(make_model, train_ae, p.ae_restarts, min(p.restart_steps, p.ae_steps),
                                                      lambda m, _: cube_readout(m, train))
    log(f"Franka WM: encoder {count_params(model.encoder)} + decoder {count_params(model.decoder)} + predictor "
        f"{count_params(model.predictor)} params, {len(frames)} training frames")
    model.encoder.requires_grad_(False)
    model.eval()
    z = encode_play(model, train)
    action = torch.from_numpy(train["action"])
    batches = predictor_batches(z, action, p.horizon, p.frameskip, p.pred_batch, seed)
    pred = train_loop(lambda s: rollout_loss(model, *batches(s)), {"model": model}, list(model.predictor.parameters()),
                      OptimConfig(lr=p.pred_lr, weight_decay=p.weight_decay, warmup_frac=0.05, steps=p.pred_steps),
                      ckpt_path=scratch / "predictor.npz", ckpt_every=p.ckpt_every,
                      progress=lambda f, m="": progress(0.9 * (p.ae_steps + f * p.pred_steps) / total, "predictor " + m),
                      log=log)
    box = action_box(train["action"], p.action_quantile)
    box[:, 3] = torch.tensor([-1.0, 1.0])  # the gripper's command change is a rare jump (a grasp, a release): all of it
    model.action_box.copy_(box)
    metrics.update({f"predictor/{k}": v for k, v in pred.items()})
    train_s = time.perf_counter() - t0
    progress(0.9, "diagnostics")
    z_val = encode_play(model, val)
    report = {
        "probe": object_probe(z, train, z_val, val, 2 * cfg.keypoints),
        "prediction": prediction_error(model, z_val, torch.from_numpy(val["action"]), p.horizon, p.frameskip),
        "action_box": model.action_box.tolist(),
        "encoder_restarts": {"chosen": chosen, "scores_cube_m": [round(v, 4) for v in scores]},
        "params": {"encoder": count_params(model.encoder), "decoder": count_params(model.decoder),
                   "predictor": count_params(model.predictor)},
        "config": json.loads(cfg.to_json()), "train_seconds": train_s, "threads": torch.get_num_threads(),
        "final": {k: float(np.mean(v[-max(1, len(v) // 20):])) for k, v in metrics.items()
                  if k.split("/")[-1] not in ("step", "lr", "step_s")},
    }
    return model, metrics, report
