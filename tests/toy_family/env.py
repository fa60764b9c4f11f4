"""A point on the plane that moves by 0.1 x its action per step (actions in [-1, 1]^2), solved within
0.15 of the goal: hwm.eval's Env interface, state-only (nothing rendered)."""
from __future__ import annotations

import numpy as np

STEP, RADIUS = 0.1, 0.15


class PointEnv:
    def __init__(self):
        self.xy, self.goal = np.zeros(2), np.zeros(2)

    def reset_to(self, qpos, qvel=(0.0, 0.0)):
        self.xy = np.asarray(qpos, dtype=np.float64)[:2].copy()
        return None

    def set_goal(self, goal) -> None:
        self.goal = np.asarray(goal, dtype=np.float64)[:2]

    def render_at(self, qpos, qvel=(0.0, 0.0)):
        return None

    def step(self, action, render: bool = True):
        self.xy = self.xy + STEP * np.clip(np.asarray(action, dtype=np.float64), -1, 1)
        d = float(np.linalg.norm(self.xy - self.goal))
        return None, {"xy": self.xy.copy(), "vel": np.zeros(2), "success": d < RADIUS, "distance": d}


def rollout(z0, actions):
    """The simulator as the world model: z0 (M, 2), actions (M, T, 2) -> states (M, T, 2)."""
    import torch

    return z0[:, None] + STEP * torch.cumsum(actions.clamp(-1, 1), dim=1)
