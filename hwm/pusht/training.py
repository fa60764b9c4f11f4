"""Data plumbing and diagnostics of the Push-T world models (hwm.pusht.wm).

The frozen encoder turns the episodes into latents once; both the low-level predictor and the
high level then train on windows of those vectors (milliseconds per batch, not a pass of convs).
"""
from __future__ import annotations

import numpy as np
import torch

from hwm.training import windows

KEYS = ("obs", "qpos", "qvel", "action")


def load_episodes(paths) -> dict[str, np.ndarray]:
    """Concatenate `episodes.npz` shards: obs (E, T+1, S, S, 3) uint8, qpos (E, T+1, 5), qvel, action.
    Each shard is copied into arrays allocated once, so the peak is the data plus one shard (a plain
    concatenate holds every shard twice: 9.4 GB for 4000 episodes of 64-px frames)."""
    paths = list(paths)
    counts = []
    for p in paths:
        with np.load(p, allow_pickle=False) as d:
            counts.append(len(d["qpos"]))
    out: dict[str, np.ndarray] = {}
    at = 0
    for p, n in zip(paths, counts):
        with np.load(p, allow_pickle=False) as d:
            for k in KEYS:
                x = d[k]
                if k not in out:
                    out[k] = np.empty((sum(counts), *x.shape[1:]), dtype=x.dtype)
                elif x.shape[1:] != out[k].shape[1:]:
                    raise ValueError("Push-T shards of different episode lengths or resolutions; regenerate them with one setting")
                out[k][at:at + n] = x
                del x
        at += n
    return out


@torch.no_grad()
def encode_episodes(model, obs: np.ndarray, qpos: np.ndarray, qvel: np.ndarray, chunk: int = 1024) -> torch.Tensor:
    """-> z (E, T+1, D) of every frame (the encoder in eval mode, no gradient)."""
    E, T1 = obs.shape[:2]
    o = torch.from_numpy(obs.reshape(E * T1, *obs.shape[2:]))
    q = torch.from_numpy(qpos.reshape(E * T1, -1)).float()
    v = torch.from_numpy(qvel.reshape(E * T1, -1)).float()
    z = torch.cat([model.encode(o[i:i + chunk], q[i:i + chunk], v[i:i + chunk]) for i in range(0, E * T1, chunk)])
    return z.view(E, T1, -1)


def _ridge(x: np.ndarray, y: np.ndarray, ridge: float = 1e-4) -> np.ndarray:
    x1 = np.c_[x, np.ones(len(x))]
    return np.linalg.solve(x1.T @ x1 + ridge * len(x1) * np.eye(x1.shape[1]), x1.T @ y)


def pose_probe(kp_train: torch.Tensor, qpos_train: np.ndarray, kp_val: torch.Tensor, qpos_val: np.ndarray,
               fit_frames: int = 20000) -> dict:
    """An affine map from the block's channel (keypoints, or the learned pose) to the block's (x, y,
    cos, sin), fitted on training frames and scored on held-out ones: what of the block's pose the
    latent holds, in the success test's units."""
    def target(q):
        return np.c_[q[:, 2:4], np.cos(q[:, 4]), np.sin(q[:, 4])]

    x_tr, q_tr = kp_train.reshape(-1, kp_train.shape[-1]).numpy(), qpos_train.reshape(-1, 5)
    sel = np.random.default_rng(0).permutation(len(x_tr))[:fit_frames]
    w = _ridge(x_tr[sel], target(q_tr[sel]))
    x_va, q_va = kp_val.reshape(-1, kp_val.shape[-1]).numpy(), qpos_val.reshape(-1, 5)
    pred, y = np.c_[x_va, np.ones(len(x_va))] @ w, target(q_va)
    r2 = 1 - ((pred - y) ** 2).mean(0) / y.var(0)
    angle_err = np.abs(np.angle(np.exp(1j * (np.arctan2(pred[:, 3], pred[:, 2]) - q_va[:, 4]))))
    return {"r2": {k: round(float(v), 4) for k, v in zip(("block_x", "block_y", "cos", "sin"), r2)},
            "block_pos_err": round(float(np.linalg.norm(pred[:, :2] - y[:, :2], axis=1).mean()), 2),
            "block_angle_err_deg": round(float(np.degrees(angle_err).mean()), 2)}


@torch.no_grad()
def prediction_error(model, z: torch.Tensor, action: torch.Tensor, horizon: int, frameskip: int,
                     n: int = 512) -> dict:
    """The block channel's MSE after 1..horizon planned steps on held-out windows, and of "nothing moves"."""
    E, T1 = z.shape[:2]
    rng = np.random.default_rng(0)
    zz, aa = windows(z, action, rng.integers(0, T1 - frameskip * horizon, n), rng.integers(0, E, n), horizon, frameskip)
    return rollout_vs_copy(model.rollout(zz[:, 0], aa), zz, model.cfg.block_dims)


def predictability_weights(model, z: torch.Tensor, action: torch.Tensor, frameskip: int, n: int = 4096) -> torch.Tensor:
    """(K,) weights, mean 1, proportional to 1 / each keypoint's 1-step prediction MSE on windows of z:
    a diagonal-Gaussian planning cost. Keypoints parked on the empty table jitter from frame to frame
    (measured: 10-26 units per step with the block still); the plain distance lets that noise, in
    the goal's latent and in the predictions, outweigh the few keypoints that follow the block."""
    E, T1 = z.shape[:2]
    rng = np.random.default_rng(1)
    zz, aa = windows(z, action, rng.integers(0, T1 - frameskip, n), rng.integers(0, E, n), 1, frameskip)
    K = model.cfg.keypoints
    mse = ((model.rollout(zz[:, 0], aa)[:, 0] - zz[:, 1]) ** 2)[:, : 2 * K].reshape(-1, K, 2).sum(-1).mean(0)
    w = 1.0 / mse.clamp_min(1e-8)
    return w / w.mean()


def rollout_vs_copy(pred: torch.Tensor, z: torch.Tensor, k2: int) -> dict:
    """pred (B, T, D) from z[:, 0]; z (B, T+1, D) encoded -> MSE per step of the block's channel
    (its first k2 entries) and of the agent's xy, the model's and "nothing moves"'s; ratio: the
    block channel's at the last step."""
    def per_step(x, lo, hi):
        return [round(float(v), 6) for v in (x[..., lo:hi] ** 2).mean(dim=(0, 2))]
    model, copy = pred - z[:, 1:], z[:, :1] - z[:, 1:]
    out = {"model": per_step(model, 0, k2), "copy": per_step(copy, 0, k2),
           "agent_model": per_step(model, k2, k2 + 2), "agent_copy": per_step(copy, k2, k2 + 2)}
    out["ratio"] = round(out["model"][-1] / max(out["copy"][-1], 1e-12), 4)
    return out


def _pose_errors(pred: torch.Tensor, true: torch.Tensor) -> dict:
    """pred, true (B, m, D) pose latents -> per step: block position and agent position error in
    table units, block angle error in degrees (the success test's quantities), means over B."""
    def units(x):
        return [round(float(v), 2) for v in x.norm(dim=-1).mul(256.0).mean(0)]
    u, g = pred[..., 2:4], true[..., 2:4]
    angle = torch.atan2(u[..., 1] * g[..., 0] - u[..., 0] * g[..., 1], (u * g).sum(-1)).abs().rad2deg().mean(0)
    return {"block_units": units(pred[..., :2] - true[..., :2]), "angle_deg": [round(float(v), 2) for v in angle],
            "agent_units": units(pred[..., 4:6] - true[..., 4:6])}


@torch.no_grad()
def highlevel_vs_lowlevel(low, high, z: torch.Tensor, action: torch.Tensor, gap: int = 10, steps: int = 4,
                          n: int = 1024) -> dict:
    """The paper's §5.2 comparison on held-out windows (z (E, T+1, D) encoded, action (E, T, 2)): the
    high level's waypoint after m = 1..steps macro-steps of `gap` env steps each, the low level's
    rollout over the same m·gap env actions, and "nothing moves", each against the encoded frame
    there, in the success test's units (pose latent only; {} for keypoints). The hierarchy can only
    help where the high level predicts the far frames better than the low level's own rollout."""
    fs = low.cfg.frameskip
    if low.cfg.encoder != "pose" or gap % fs or gap > high.cfg.max_gap:
        return {}
    per = gap // fs
    E, T1 = z.shape[:2]
    rng = np.random.default_rng(5)
    zz, aa = windows(z, action, rng.integers(0, T1 - gap * steps, n), rng.integers(0, E, n), per * steps, fs)
    waypoints = zz[:, ::per]  # (n, steps + 1, D)
    chunks = torch.zeros(n, steps, high.cfg.max_gap, 2)
    chunks[:, :, :gap] = aa.reshape(n, steps, gap, 2)
    mask = torch.zeros(n, steps, high.cfg.max_gap)
    mask[:, :, :gap] = 1.0
    high_pred = high.rollout(waypoints[:, 0], high.macro_actions(chunks, mask, waypoints[:, :-1]))
    low_pred = low.rollout(zz[:, 0], aa)[:, per - 1::per]
    true = waypoints[:, 1:]
    return {"env_steps": [gap * (m + 1) for m in range(steps)], "high": _pose_errors(high_pred, true),
            "low": _pose_errors(low_pred, true), "copy": _pose_errors(waypoints[:, :1].expand_as(true), true)}
