"""Training plumbing shared by the low- and high-level world models.

- `WindowStream`: random fixed-length windows from `episodes.npz` shards, a few shards in memory
  at a time (the paper's 5M frames never sit in RAM). Batch `s` is a pure function of
  (seed, s), so a resumed run sees exactly the batches the killed one would have.
- `lr_at`: linear warm-up then cosine decay to `final_lr_frac` x peak (the PLDM schedule).
- `train_loop`: Adam steps with per-step metrics and an npz checkpoint (weights, Adam state,
  metrics so far) written atomically every `ckpt_every` steps; restarts from it when present.
"""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch


def resolve_device(device: str) -> str:
    """'auto' -> 'cuda' when available, else 'cpu'."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed % (2**63))
    np.random.seed(seed % (2**32))


# --- data -----------------------------------------------------------------------------------

def load_shard(path, keys=("obs", "qpos", "qvel", "action")) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in keys}


class WindowStream:
    """Windows of `window` frames (window-1 actions) from a list of `episodes.npz` shards.

    An epoch visits the shards in a seeded random order, `shards_in_memory` at a time; each
    visit draws as many random windows as the group holds frames / window, so an epoch covers
    each frame about once.
    """

    def __init__(self, paths, window: int, batch_size: int, seed: int, shards_in_memory: int = 4,
                 keys=("obs", "qpos", "qvel", "action")):
        self.paths = [Path(p) for p in paths]
        self.window, self.batch_size, self.seed = window, batch_size, int(seed) % (2**63)
        self.group_size = max(1, min(shards_in_memory, len(self.paths)))
        self.keys = keys
        self.episodes, self.frames = [], None
        for p in self.paths:  # only the small action array is read to learn the shard sizes
            with np.load(p, allow_pickle=False) as data:
                E, T = data["action"].shape[:2]
            self.episodes.append(E)
            if self.frames is None:
                self.frames = T + 1
            if T + 1 != self.frames:
                raise ValueError(f"{p}: episodes of {T + 1} frames, others have {self.frames}")
        if self.frames < window:
            raise ValueError(f"episodes have {self.frames} frames, window needs {window}")
        self.visits_per_epoch = math.ceil(len(self.paths) / self.group_size)
        self._cache_key, self._cache = None, None

    def _group(self, visit: int) -> list[int]:
        epoch, g = divmod(visit, self.visits_per_epoch)
        order = np.random.default_rng([self.seed, 1, epoch]).permutation(len(self.paths))
        return sorted(order[g * self.group_size:(g + 1) * self.group_size].tolist())

    def _batches_in_visit(self, group: list[int]) -> int:
        n_frames = sum(self.episodes[i] for i in group) * self.frames
        return max(1, n_frames // (self.window * self.batch_size))

    def locate(self, step: int) -> tuple[int, int]:
        """-> (visit, batch index inside the visit) of global batch `step`."""
        visit = 0
        while True:
            n = self._batches_in_visit(self._group(visit))
            if step < n:
                return visit, step
            step -= n
            visit += 1

    def _load(self, group: list[int]) -> dict[str, np.ndarray]:
        if self._cache_key != tuple(group):
            self._cache = None  # free the previous group first
            shards = [load_shard(self.paths[i], self.keys) for i in group]
            self._cache = {k: np.concatenate([s[k] for s in shards]) for k in self.keys}
            self._cache_key = tuple(group)
        return self._cache

    def batch(self, step: int) -> dict[str, np.ndarray]:
        """Global batch number `step`: obs (B, L, H, W, 3) uint8, qpos/qvel (B, L, 2), action (B, L-1, 2)."""
        visit, j = self.locate(step)
        group = self._group(visit)
        data = self._load(group)
        n_ep = data["action"].shape[0]
        rng = np.random.default_rng([self.seed, 2, visit, j])
        ep = rng.integers(0, n_ep, self.batch_size)
        start = rng.integers(0, self.frames - self.window + 1, self.batch_size)
        idx = start[:, None] + np.arange(self.window)[None]  # (B, L)
        out = {}
        for k in self.keys:
            if k == "action":
                out[k] = data[k][ep[:, None], idx[:, :-1]]
            else:
                out[k] = data[k][ep[:, None], idx]
        return out

    def steps_per_epoch(self) -> int:
        return sum(self._batches_in_visit(self._group(v)) for v in range(self.visits_per_epoch))


# --- predictor windows over encoded episodes (z (E, T+1, D), action (E, T, A)) ----------

def windows(z: torch.Tensor, action: torch.Tensor, start: np.ndarray, ep: np.ndarray, horizon: int,
            frameskip: int) -> tuple[torch.Tensor, torch.Tensor]:
    """-> latents every `frameskip` frames (B, horizon+1, D) and the actions between them
    flattened per planned step (B, horizon, frameskip * action_dim)."""
    e = torch.from_numpy(ep)[:, None]
    frames = torch.from_numpy(start[:, None] + np.arange(0, frameskip * horizon + 1, frameskip)[None])
    steps = torch.from_numpy(start[:, None] + np.arange(frameskip * horizon)[None])
    return z[e, frames], action[e, steps].reshape(len(ep), horizon, -1)


def predictor_batches(z: torch.Tensor, action: torch.Tensor, horizon: int, frameskip: int, batch: int,
                      seed: int) -> Callable[[int], tuple[torch.Tensor, torch.Tensor]]:
    """batch(step) -> windows of that step: a pure function of (seed, step), so a resumed run
    sees the batches the killed one would have."""
    E, T1 = z.shape[:2]
    if T1 <= frameskip * horizon:
        raise ValueError(f"episodes of {T1} frames are too short for {horizon} planned steps of {frameskip}")

    def at(step: int):
        rng = np.random.default_rng([seed % 2**63, 2, step])
        return windows(z, action, rng.integers(0, T1 - frameskip * horizon, batch), rng.integers(0, E, batch),
                       horizon, frameskip)
    return at


def action_box(action: np.ndarray, quantile: float) -> torch.Tensor:
    """action (..., A) -> (2, A): each dimension's [1 - quantile, quantile] quantile, the box a
    planner's actions are kept in so that it asks the model only for what the data showed it
    (quantile 0: the env's whole [-1, 1])."""
    a = np.asarray(action, dtype=np.float64).reshape(-1, np.shape(action)[-1])
    if quantile <= 0:
        return torch.tensor([[-1.0] * a.shape[1], [1.0] * a.shape[1]])
    lo, hi = np.quantile(a, 1 - quantile, axis=0), np.quantile(a, quantile, axis=0)
    return torch.as_tensor(np.stack([np.minimum(lo, 0.0), np.maximum(hi, 0.0)]), dtype=torch.float32)


# --- optimisation ---------------------------------------------------------------------------

@dataclass
class OptimConfig:
    lr: float = 0.0088  # peak learning rate (batch-scaled, as the released code runs it)
    weight_decay: float = 1e-6
    warmup_frac: float = 0.1  # linear warm-up over this fraction of the steps
    final_lr_frac: float = 0.001  # cosine decays to this fraction of the peak
    steps: int = 1000  # optimiser steps in total
    grad_clip: float = 0.0  # 0 = no clipping


def lr_at(step: int, cfg: OptimConfig) -> float:
    warm = max(1, int(cfg.warmup_frac * cfg.steps))
    if step < warm:
        return cfg.lr * (step + 1) / warm
    progress = (step - warm) / max(1, cfg.steps - warm)
    final = cfg.lr * cfg.final_lr_frac
    return final + 0.5 * (cfg.lr - final) * (1 + math.cos(math.pi * min(1.0, progress)))


# --- checkpoints (npz, no pickle) -------------------------------------------------------------

def _optimizer_arrays(opt: torch.optim.Optimizer) -> dict[str, np.ndarray]:
    sd = opt.state_dict()
    arrays = {"opt/param_groups_json": np.array(json.dumps(sd["param_groups"]))}
    for idx, state in sd["state"].items():
        for k, v in state.items():
            arrays[f"opt/state/{idx}/{k}"] = torch.as_tensor(v).detach().cpu().numpy()
    return arrays


def _load_optimizer_arrays(opt: torch.optim.Optimizer, arrays: dict[str, np.ndarray], device) -> None:
    state: dict[int, dict] = {}
    for name, v in arrays.items():
        if name.startswith("opt/state/"):
            _, _, idx, k = name.split("/", 3)
            t = torch.from_numpy(np.array(v))
            state.setdefault(int(idx), {})[k] = t if k == "step" else t.to(device)
    opt.load_state_dict({"state": state, "param_groups": json.loads(str(arrays["opt/param_groups_json"]))})


def save_checkpoint(path: Path, modules: dict[str, torch.nn.Module], opt: torch.optim.Optimizer,
                    step: int, metrics: dict[str, list[float]]) -> None:
    arrays = {"step": np.array(step, dtype=np.int64)}
    for name, m in modules.items():
        for k, v in m.state_dict().items():
            arrays[f"w/{name}/{k}"] = v.detach().cpu().numpy()
    arrays.update(_optimizer_arrays(opt))
    for k, v in metrics.items():
        arrays[f"metrics/{k}"] = np.asarray(v, dtype=np.float64)
    path = Path(path)
    tmp = path.with_suffix(".tmp.npz")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)  # atomic: a kill mid-write leaves the previous checkpoint intact


def load_checkpoint(path: Path, modules: dict[str, torch.nn.Module], opt: torch.optim.Optimizer,
                    device) -> tuple[int, dict[str, list[float]]]:
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    for name, m in modules.items():
        pre = f"w/{name}/"
        m.load_state_dict({k[len(pre):]: torch.from_numpy(np.array(v)) for k, v in arrays.items()
                           if k.startswith(pre)})
    _load_optimizer_arrays(opt, arrays, device)
    metrics = {k[len("metrics/"):]: v.tolist() for k, v in arrays.items() if k.startswith("metrics/")}
    return int(arrays["step"]), metrics


# --- the loop ---------------------------------------------------------------------------------

def train_loop(
    step_loss: Callable[[int], tuple[torch.Tensor, dict[str, torch.Tensor]]],
    modules: dict[str, torch.nn.Module],
    params: list[torch.nn.Parameter],
    cfg: OptimConfig,
    ckpt_path: Path | None = None,
    ckpt_every: int = 100,
    progress: Callable[..., None] | None = None,
    log: Callable[[str], None] | None = None,
    device: str = "cpu",
    stop: int | None = None,
) -> dict[str, np.ndarray]:
    """Runs optimiser steps [resumed step, stop or cfg.steps) of cfg's schedule; `step_loss(step)`
    builds the batch of that step and returns (loss, terms). Returns per-step metrics (one entry
    per optimiser step). A run stopped at `stop` checkpoints there, and a later call resumes it."""
    opt = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    start, metrics = 0, {}
    if ckpt_path is not None and Path(ckpt_path).exists():
        start, metrics = load_checkpoint(ckpt_path, modules, opt, device)
        if log:
            log(f"resumed from {ckpt_path} at step {start}")
    end = cfg.steps if stop is None else min(stop, cfg.steps)
    for step in range(start, end):
        lr = lr_at(step, cfg)
        for g in opt.param_groups:
            g["lr"] = lr
        t_step = time.perf_counter()
        loss, terms = step_loss(step)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        row = {"loss": float(loss.detach()), "lr": lr, **{k: float(v) for k, v in terms.items()}}
        for k, v in row.items():
            metrics.setdefault(k, []).append(v)
        metrics.setdefault("step", []).append(step)
        metrics.setdefault("step_s", []).append(time.perf_counter() - t_step)
        done = step + 1
        if ckpt_path is not None and (done % ckpt_every == 0 or done == end):  # the last one lets a later phase resume
            save_checkpoint(ckpt_path, modules, opt, done, metrics)
        if progress and (done % 10 == 0 or done == cfg.steps):
            progress(done / cfg.steps, f"step {done}/{cfg.steps} loss {row['loss']:.4f}")
    return {k: np.asarray(v) for k, v in metrics.items()}
