"""The Push-T rows of the planning ladder: the simulator as the world model, with a state cost.

`PushTDynamics.rollout` is a planner's world model (``z0 (M, 7), actions (M, T, A) -> (M, T, 7)``)
that steps the true physics: z = [qpos (5), agent velocity (2)] is the whole state (the block
keeps no velocity between steps, ``hwm.pusht.env``), so setting it is exact. One planned action
is ``frameskip`` env actions (DINO-WM plans with a frameskip of 5: A = 2 × 5).
`state_cost` scores predicted states by DINO-WM's success test, scaled: the position error over
20 plus the angle error over π/9, so a cost below 1 on both terms is a success; `final_state_cost`
scores the last predicted state only (DINO-WM's objective), which under receding-horizon MPC
lets every replan postpone the goal to the end of its horizon (measured: tests/test_pusht_stages.py).
"""
from __future__ import annotations

import numpy as np
import torch

from hwm.pusht.env import SUCCESS_ANGLE, SUCCESS_POS, PushTEnv


class PushTDynamics:
    def __init__(self, frameskip: int = 5):
        self.env = PushTEnv(render=False)
        self.frameskip = frameskip

    @staticmethod
    def state(qpos: np.ndarray, qvel: np.ndarray) -> torch.Tensor:
        """-> z (b, 7) = [agent xy, block xy, angle, agent velocity]."""
        return torch.as_tensor(np.c_[np.atleast_2d(qpos), np.atleast_2d(qvel)], dtype=torch.float32)

    def rollout(self, z0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """z0 (M, 7), actions (M, T, 2 * frameskip) -> the state after each planned step (M, T, 7)."""
        z = z0.detach().cpu().double().numpy()
        acts = actions.detach().cpu().double().numpy().reshape(len(z), actions.shape[1], self.frameskip, 2).tolist()
        out = np.empty((len(z), len(acts[0]) if len(z) else 0, 7))
        env = self.env
        for i in range(len(z)):
            env.reset_to(z[i, :5], z[i, 5:7])
            for t, step_actions in enumerate(acts[i]):
                env.advance(step_actions)  # physics only: the state is read once per planned step
                out[i, t, :5], out[i, t, 5:] = env.qpos, env.qvel
        return torch.as_tensor(out, dtype=torch.float32, device=z0.device)


def scaled_distance(states: torch.Tensor, z_goal: torch.Tensor) -> torch.Tensor:
    """states (M, T, 7), z_goal (M, 7) -> (M, T): position error / 20 + angle error / (π/9)."""
    pos = (states[..., :4] - z_goal[:, None, :4]).norm(dim=-1) / SUCCESS_POS
    d = (states[..., 4] - z_goal[:, None, 4]).abs() % (2 * np.pi)
    return pos + torch.minimum(d, 2 * np.pi - d) / SUCCESS_ANGLE


def state_cost(states: torch.Tensor, z_goal: torch.Tensor) -> torch.Tensor:
    """(M,): the scaled distance summed over every predicted step: the sooner, the cheaper."""
    return scaled_distance(states, z_goal).sum(dim=1)


def final_state_cost(states: torch.Tensor, z_goal: torch.Tensor) -> torch.Tensor:
    """(M,): the scaled distance of the last predicted step only."""
    return scaled_distance(states, z_goal)[:, -1]


def agent_cost(states: torch.Tensor, z_goal: torch.Tensor) -> torch.Tensor:
    """(M,): the agent's distance to its goal position / 20, summed over the predicted steps; the
    block is not in it (the simulator's agent-only row)."""
    return ((states[..., :2] - z_goal[:, None, :2]).norm(dim=-1) / SUCCESS_POS).sum(dim=1)
