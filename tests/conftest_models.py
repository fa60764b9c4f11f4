"""Synthetic Diverse-Maze-format data for the world-model tests (imported explicitly).

A point with damped velocity driven by random actions in an open 10x10 room (border walls),
rendered with numpy (checker floor, grey walls, green disc): the `episodes.npz` / `stats.json`
format of ARCHITECTURE.md, small enough to train on in seconds.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from stages.api import InputArtifact, JobContext


def render_spec(res: int = 64) -> dict:
    """The hwm.maze.env.RenderSpec these frames imitate (what datagen records for real ones)."""
    return {"resolution": res, "agent_radius": 0.4, "render_samples": 4}


def render(xy: np.ndarray, res: int = 64, radius: float = 0.4) -> np.ndarray:
    """World (x, y) -> (res, res, 3) uint8 top-down frame of a 10x10 room."""
    px = (np.arange(res) + 0.5) * 10.0 / res  # pixel centres in cell units
    row, col = np.meshgrid(px, px, indexing="ij")
    img = np.where(((row.astype(int) + col.astype(int)) % 2 == 0)[..., None], [200, 200, 190], [150, 150, 140])
    wall = (row < 1) | (row >= 9) | (col < 1) | (col >= 9)
    img[wall] = [90, 90, 110]
    r_agent, c_agent = 5.0 - xy[1], xy[0] + 5.0
    img[(row - r_agent) ** 2 + (col - c_agent) ** 2 < radius**2] = [40, 200, 40]
    return img.astype(np.uint8)


def random_episodes(rng: np.random.Generator, n: int, steps: int, res: int = 64) -> dict[str, np.ndarray]:
    obs = np.empty((n, steps + 1, res, res, 3), np.uint8)
    qpos = np.empty((n, steps + 1, 2), np.float32)
    qvel = np.empty((n, steps + 1, 2), np.float32)
    action = np.empty((n, steps, 2), np.float32)
    for e in range(n):
        pos, vel = rng.uniform(-3.5, 3.5, 2), rng.normal(0, 1, 2)
        for t in range(steps + 1):
            qpos[e, t], qvel[e, t] = pos, vel
            obs[e, t] = render(pos, res)
            if t == steps:
                break
            ang, mag = rng.uniform(0, 2 * np.pi), rng.uniform(0, 1)
            a = mag * np.array([np.cos(ang), np.sin(ang)])
            action[e, t] = a
            vel = np.clip(0.8 * vel + 0.95 * a, -5, 5)
            pos = np.clip(pos + 0.1 * vel, -3.9, 3.9)
    return {"obs": obs, "qpos": qpos, "qvel": qvel, "action": action}


def make_shards(root: Path, n_shards: int = 2, episodes: int = 6, steps: int = 20, res: int = 64,
                seed: int = 0, prefix: str = "shard") -> list[Path]:
    """Writes root/<prefix><k>/episodes.npz; returns the shard directories."""
    rng = np.random.default_rng(seed)
    dirs = []
    for k in range(n_shards):
        d = root / f"{prefix}{k}"
        d.mkdir(parents=True, exist_ok=True)
        ep = random_episodes(rng, episodes, steps, res)
        with open(d / "episodes.npz", "wb") as f:
            np.savez(f, **ep, layout=np.full(episodes, k, np.int32), layout_names=np.array([f"T{k:02d}"]))
        dirs.append(d)
    return dirs


def write_stats(root: Path, shard_dirs: list[Path]) -> Path:
    d = root / "stats"
    d.mkdir(parents=True, exist_ok=True)
    eps = [np.load(s / "episodes.npz") for s in shard_dirs]
    obs = np.concatenate([e["obs"].reshape(-1, 3) for e in eps]).astype(np.float64)
    act = np.concatenate([e["action"].reshape(-1, 2) for e in eps])
    vel = np.concatenate([e["qvel"].reshape(-1, 2) for e in eps])
    stats = {"obs_mean": obs.mean(0).tolist(), "obs_std": obs.std(0).tolist(),
             "action_mean": act.mean(0).tolist(), "action_std": act.std(0).tolist(),
             "vel_mean": vel.mean(0).tolist(), "vel_std": vel.std(0).tolist(),
             "render": render_spec(eps[0]["obs"].shape[2])}
    (d / "stats.json").write_text(json.dumps(stats))
    return d


def make_ctx(root: Path, stage: str, inputs: dict[str, list[Path]], seed: int = 1, name: str = "job") -> JobContext:
    out, scratch = root / name / "out", root / name / "scratch"
    out.mkdir(parents=True, exist_ok=True)
    scratch.mkdir(parents=True, exist_ok=True)
    def summary(d: Path) -> dict:  # a shard's summary records its render spec, as datagen's does
        if not (d / "episodes.npz").exists():
            return {}
        with np.load(d / "episodes.npz") as z:
            return {"render": render_spec(z["obs"].shape[2])}

    arts = {k: [InputArtifact(k, f"{k}{i:02d}" + "0" * 58, p, {}, summary(p)) for i, p in enumerate(v)]
            for k, v in inputs.items()}
    return JobContext(key=name + "0" * 60, stage=stage, seed=seed, out=out, scratch=scratch, inputs=arts,
                      threads=1, log=logging.getLogger("test"))
