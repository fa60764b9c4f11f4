"""Offline Push-T data: a scripted pushing policy with noise (DINO-WM's 18,500 released
trajectories cannot be downloaded here).

Each episode starts from a random state drawn like the reference env's reset (agent anywhere on
the table, block centre in [100, 400]², any angle) and repeats pushes: pick a point on the T's
outline, go round to just outside it (via a point 60 units out along its normal, so the way there
mostly does not drag the block), then push inward along the normal for a random depth, with noisy
actions throughout, at most 25 units per step (a demonstrator's pace; DINO-WM's d counts
steps of such data); one push in five is a burst of random actions instead. Pushes at points off
the centre of gravity turn the block, so positions and angles both get covered.
"""
from __future__ import annotations

import numpy as np

from hwm.pusht.env import ACTION_SCALE, AGENT_RADIUS, PushTEnv, t_shapes


def random_state(rng: np.random.Generator) -> np.ndarray:
    """qpos: agent xy U[50, 450]², block xy U[100, 400]², angle U[0, 2π) (the reference's ranges)."""
    return np.array([*rng.uniform(50, 450, 2), *rng.uniform(100, 400, 2), rng.uniform(0, 2 * np.pi)])


def outline_point(env: PushTEnv, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A random point on the T's outline (edges weighted by length) and its outward normal, in
    table coordinates. Edges shared by the bar and the stem are inside the T and skipped."""
    edges = []
    for poly in t_shapes():
        pts = np.array([tuple(env.block.local_to_world(v)) for v in poly])
        centre = pts.mean(0)
        for i in range(len(pts)):
            a, b = pts[i], pts[(i + 1) % len(pts)]
            mid = (a + b) / 2
            n = np.array([b[1] - a[1], a[0] - b[0]]) / max(np.linalg.norm(b - a), 1e-9)
            if np.dot(n, mid - centre) < 0:
                n = -n
            if not _inside_t(env, mid + 2 * n):
                edges.append((a, b, n))
    lengths = np.array([np.linalg.norm(b - a) for a, b, _ in edges])
    a, b, n = edges[rng.choice(len(edges), p=lengths / lengths.sum())]
    return a + rng.uniform(0.1, 0.9) * (b - a), n


def _inside_t(env: PushTEnv, point: np.ndarray) -> bool:
    return any(s.point_query(tuple(point)).distance < 0 for s in env.block.shapes)


MAX_STEP = 0.25  # action norm: 25 units per 0.1 s step, a human demonstrator's pace (not the 100 allowed)


def _toward(env: PushTEnv, target: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
    """A relative action that moves the agent toward `target` (norm at most MAX_STEP), noised."""
    step = (target - np.asarray(env.agent.position)) / ACTION_SCALE
    step = step * min(1.0, MAX_STEP / max(float(np.linalg.norm(step)), 1e-9))
    return np.clip(step + rng.normal(0, noise, 2), -1, 1)


def push_actions(env: PushTEnv, rng: np.random.Generator, noise: float = 0.05):
    """Yield the actions of one push (or one random burst), reading the env as it goes."""
    if rng.random() < 0.2:
        for _ in range(rng.integers(3, 10)):
            yield rng.uniform(-MAX_STEP, MAX_STEP, 2)
        return
    p, n = outline_point(env, rng)
    for waypoint, steps in ((p + 60 * n, 20), (p + (AGENT_RADIUS + 3) * n, 8)):
        for _ in range(steps):
            if np.linalg.norm(waypoint - np.asarray(env.agent.position)) < 5:
                break
            yield _toward(env, waypoint, rng, noise)
    depth = rng.uniform(20, 80)
    target = p - depth * n
    for _ in range(rng.integers(6, 20)):
        yield _toward(env, target, rng, noise) * rng.uniform(0.3, 1.0)


def scripted_episode(env: PushTEnv, rng: np.random.Generator, steps: int = 100,
                     noise: float = 0.05) -> dict[str, np.ndarray]:
    """One episode: obs (T+1, S, S, 3) uint8, qpos (T+1, 5), qvel (T+1, 2), action (T, 2) float32."""
    s = env.resolution
    obs = np.empty((steps + 1, s, s, 3), dtype=np.uint8)
    qpos = np.empty((steps + 1, 5), dtype=np.float32)
    qvel = np.empty((steps + 1, 2), dtype=np.float32)
    action = np.empty((steps, 2), dtype=np.float32)
    obs[0] = env.reset_to(random_state(rng))
    qpos[0], qvel[0] = env.qpos, env.qvel
    t = 0
    while t < steps:
        for a in push_actions(env, rng, noise):
            if t == steps:
                break
            action[t] = a
            obs[t + 1], info = env.step(a)
            qpos[t + 1], qvel[t + 1] = info["qpos"], info["vel"]
            t += 1
    return {"obs": obs, "qpos": qpos, "qvel": qvel, "action": action}


def coverage(qpos: np.ndarray, bins: int = 8) -> dict[str, float]:
    """How much of the block's pose space episodes visit: the share of occupied cells of a
    bins × bins grid of block positions over [50, 460]² and of `bins` angle sectors, and the share
    of steps in which the block moved (more than 0.5 units or 0.01 rad)."""
    q = qpos.reshape(-1, qpos.shape[-1])
    xy_cells = np.floor((q[:, 2:4] - 50) / (410 / bins)).clip(0, bins - 1).astype(int)
    angle_cells = np.floor(q[:, 4] % (2 * np.pi) / (2 * np.pi / bins)).clip(0, bins - 1).astype(int)
    d = np.diff(qpos, axis=-2).reshape(-1, qpos.shape[-1])
    da = np.abs((d[:, 4] + np.pi) % (2 * np.pi) - np.pi)
    moved = (np.linalg.norm(d[:, 2:4], axis=1) > 0.5) | (da > 0.01)
    return {"block_xy_cells": len({tuple(c) for c in xy_cells}) / bins**2,
            "block_angle_sectors": len(set(angle_cells.tolist())) / bins,
            "block_moved_steps": float(moved.mean())}
