"""Offline Franka play data: random chains of scripted primitives with correlated action noise.

The paper's Franka models learn from DROID and RoboSet (unlabeled play and teleoperation clips);
neither can be downloaded here, so play is scripted in the same action space the planners use.
An episode starts from a random layout (the cube anywhere on the free part of the table, the
drawer at any opening, the arm near home) and chains primitives drawn from a small Markov chain —
reach above a point (mostly the cube), descend, grasp, lift, move, release, reach the handle,
pull, push — so grasps, carries, drops, pushes along the table and drawer motions all occur,
each in many partial and failed variants. Each primitive heads for its waypoint at a random
speed; an Ornstein-Uhlenbeck process is added to the commanded motion, so the noise is smooth
over several steps (as a teleoperator's is) rather than white.

The recorded action is the env's *measured* change (`info["action"]`), as the paper records
`a_k = p_{k+1} − p_k`; the commanded one is kept too (`command`).
"""
from __future__ import annotations

import numpy as np

from hwm.franka.env import HOME_Q, NQ, NV, FrankaEnv, cube_xy, default_qpos
from hwm.franka.expert import GRASP_Z, HALF_OPEN, HANDLE_GRIP_Z
from hwm.franka.scene import handle_position

CUBE_LO, CUBE_HI = (0.3, -0.3), (0.65, 0.2)  # random cube starts: reachable, clear of the drawer (y > 0.27)
PRIMITIVES = ("reach_above", "descend", "grasp", "lift", "move", "release", "reach_handle", "pull", "push")
# next primitive given the last (weights); "handle" rows apply while the gripper is at the handle
NEXT = {
    "start": {"reach_above": 6, "reach_handle": 2, "move": 2},
    "reach_above": {"descend": 7, "move": 2, "reach_handle": 1},
    "descend": {"grasp": 6, "move": 2, "lift": 2},  # a move at table height pushes whatever is there
    "grasp": {"lift": 8, "release": 2},
    "lift": {"move": 6, "descend": 2, "release": 2},
    "move": {"descend": 4, "release": 2, "reach_above": 2, "reach_handle": 2},
    "release": {"lift": 4, "reach_above": 4, "reach_handle": 2},
    "reach_handle": {"grasp": 6, "pull": 2, "push": 2},
    "pull": {"release": 5, "lift": 2, "reach_above": 2, "reach_handle": 1},  # the handle slipped out
    "push": {"release": 5, "lift": 2, "reach_above": 2, "reach_handle": 1},
    "handle": {"pull": 5, "push": 4, "release": 1},
}


def _next(last: str, at_handle: bool, rng: np.random.Generator) -> str:
    row = NEXT["handle" if at_handle and last in ("grasp", "pull", "push") else last]
    names, w = list(row), np.array(list(row.values()), float)
    return names[rng.choice(len(names), p=w / w.sum())]


class OUNoise:
    """Ornstein-Uhlenbeck noise on the 3 motion axes: stationary std `sigma`, step correlation `rho`."""

    def __init__(self, rng: np.random.Generator, sigma: float = 0.2, rho: float = 0.8):
        self.rng, self.sigma, self.rho = rng, sigma, rho
        self.x = rng.normal(0.0, sigma, 3)

    def __call__(self) -> np.ndarray:
        self.x = self.rho * self.x + self.sigma * np.sqrt(1 - self.rho**2) * self.rng.normal(size=3)
        return self.x


def random_start(env: FrankaEnv, rng: np.random.Generator) -> np.ndarray:
    """A play episode's first state: cube xy uniform on the free table, drawer closed (one in
    four) or uniform over its travel, arm joints home + N(0, 0.03 rad), gripper open."""
    drawer = 0.0 if rng.random() < 0.25 else rng.uniform(0.0, env.p.scene.drawer_travel * 0.9)
    q = default_qpos(env.p, cube_xy=rng.uniform(CUBE_LO, CUBE_HI), drawer=drawer)
    q[:7] = HOME_Q + rng.normal(0.0, 0.03, 7)
    return q


def _waypoints(env: FrankaEnv, name: str, rng: np.random.Generator) -> list[tuple[np.ndarray, float, int]]:
    """A primitive's (end-effector point, gripper command, steps to hold there) list, from the
    current state. A point a primitive does not move along keeps the current coordinate."""
    ee, g, scene = env.ee, env.gripper, env.p.scene
    cube = cube_xy(env.qpos) + rng.normal(0.0, 0.005, 2)
    table_xy = rng.uniform(CUBE_LO, CUBE_HI)
    handle = handle_position(scene, env.qpos[16])
    if name == "reach_above":
        xy = cube if rng.random() < 0.8 else table_xy
        return [(np.r_[xy, rng.uniform(0.1, 0.22)], 0.0 if rng.random() < 0.8 else g, 0)]
    if name == "descend":
        return [(np.r_[ee[:2], GRASP_Z + rng.uniform(0.0, 0.03) * (rng.random() < 0.4)], g, 0)]
    if name in ("grasp", "release"):
        shut = 1.0 if name == "grasp" else (HALF_OPEN if _at_handle(env) else 0.0)
        return [(ee, shut, int(rng.integers(2, 5)))]
    if name == "lift":
        return [(np.r_[ee[:2], rng.uniform(0.1, 0.25)], g, 0)]
    if name == "move":
        return [(np.r_[table_xy, max(ee[2], GRASP_Z)], g, 0)]
    if name == "reach_handle":
        grip = handle + [0, 0, HANDLE_GRIP_Z]
        return [(handle + [0, 0, 0.1], HALF_OPEN, 0), (grip, HALF_OPEN, 0)]
    if name in ("pull", "push"):
        travel = scene.drawer_travel
        now = float(np.clip(env.qpos[16], 0.0, travel))  # the slide's contact lets it sit a hair past either end
        to = rng.uniform(now, travel) if name == "pull" else rng.uniform(0.0, now)
        return [(handle_position(scene, to) + [0, 0, HANDLE_GRIP_Z], g, 0)]
    raise ValueError(f"unknown primitive {name!r}; one of {PRIMITIVES}")


def _at_handle(env: FrankaEnv) -> bool:
    grip = handle_position(env.p.scene, env.qpos[16]) + [0, 0, HANDLE_GRIP_Z]
    return bool(np.linalg.norm(env.ee - grip) < 0.02)


# the noise's scale per primitive: the fine ones (near the cube or the handle) get less; at full
# noise none of 10 episodes lifted the cube (a 4.5 cm cube between fingers 8 cm apart leaves ~1.5 cm of slack)
FINE = {"descend": 0.3, "grasp": 0.3, "release": 0.3, "pull": 0.5, "push": 0.5}


def primitive_actions(env: FrankaEnv, name: str, rng: np.random.Generator, noise: OUNoise, max_steps: int = 20):
    """Yield one primitive's commanded actions, reading the env as it goes: toward each waypoint
    at a random speed (0.4-1 of a unit action), OU noise added (scaled by `FINE`), until within
    8 mm (then held for the waypoint's steps) or `max_steps` steps."""
    speed, scale = rng.uniform(0.4, 1.0), FINE.get(name, 1.0)
    for target, gripper, hold in _waypoints(env, name, rng):
        held = 0
        for _ in range(max_steps + hold):
            there = np.linalg.norm(target - env.ee) < 0.008 and abs(env.gripper - gripper) < 1e-9
            if there and held >= hold:
                break
            held += int(there)
            move = np.clip((target - env.ee) / env.p.max_step_m, -speed, speed) + scale * noise()
            yield np.r_[np.clip(move, -1.0, 1.0), np.clip(gripper - env.gripper, -1.0, 1.0)]


def play_episode(env: FrankaEnv, rng: np.random.Generator, steps: int = 60) -> dict[str, np.ndarray]:
    """One episode: obs (T+1, S, S, 3) uint8, qpos (T+1, 18), qvel (T+1, 16), action (T, 4) (the
    measured change), command (T, 4) (what was sent), all float32 but obs; the same rng state
    gives the same episode."""
    s = env.p.resolution
    out = {"obs": np.empty((steps + 1, s, s, 3), np.uint8), "qpos": np.empty((steps + 1, NQ), np.float32),
           "qvel": np.empty((steps + 1, NV), np.float32), "action": np.empty((steps, 4), np.float32),
           "command": np.empty((steps, 4), np.float32)}
    out["obs"][0] = env.reset_to(random_start(env, rng))
    out["qpos"][0], out["qvel"][0] = env.qpos, env.qvel
    noise, last, t = OUNoise(rng), "start", 0
    while t < steps:
        last = _next(last, _at_handle(env), rng)
        for a in primitive_actions(env, last, rng, noise):
            if t == steps:
                break
            out["obs"][t + 1], info = env.step(a)
            out["qpos"][t + 1], out["qvel"][t + 1] = info["qpos"], info["vel"]
            out["action"][t], out["command"][t] = info["action"], a
            t += 1
    return out


def coverage(qpos: np.ndarray, bins: int = 8, cube_half: float = 0.0225, travel: float = 0.2) -> dict:
    """What episodes qpos (E, T+1, 18) (or one, (T+1, 18)) visit: the share of occupied cells of
    a bins × bins grid of cube xy over the table's reachable part (x 0.2-0.75, y ±0.45 m), the
    share of episodes in which the cube was lifted (> 2 cm off the table) or moved (> 5 cm in xy
    from its start), and the drawer opening's histogram over its travel (shares of all states)."""
    q = np.asarray(qpos, float)
    q = q[None] if q.ndim == 2 else q
    xy = q[..., 9:11].reshape(-1, 2)
    cells = np.floor((xy - [0.2, -0.45]) / [0.55 / bins, 0.9 / bins]).clip(0, bins - 1).astype(int)
    lifted = (q[..., 11] > cube_half + 0.02).any(axis=1)
    moved = (np.linalg.norm(q[..., 9:11] - q[:, :1, 9:11], axis=-1) > 0.05).any(axis=1)
    hist, _ = np.histogram(q[..., 16].ravel(), bins=5, range=(0.0, travel))
    return {"cube_xy_cells": len({tuple(c) for c in cells}) / bins**2, "lifted_episodes": float(lifted.mean()),
            "moved_episodes": float(moved.mean()), "drawer_hist": (hist / hist.sum()).round(3).tolist(),
            "drawer_moved_episodes": float((np.ptp(q[..., 16], axis=1) > 0.03).mean())}
