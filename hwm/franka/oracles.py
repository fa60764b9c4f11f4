"""The Franka rows of the planning ladder: the simulator as the world model, with a state cost.

`FrankaDynamics.rollout` is a planner's world model (``z0 (M, 37), actions (M, T, 4) -> (M, T, 37)``)
that steps the true physics, the IK included: z = [qpos (18), qvel (16), end effector (3)], and
(qpos, qvel) is the whole state (`hwm.franka.env` resets it exactly), so setting it is exact.
`state_cost` is the greedy probe's distance (`hwm.franka.greedy.state_distance`: end effector,
cube centre, drawer opening in metres, gripper command × `GRIPPER_M`) summed over the predicted steps.
Planned with a short horizon it is the paper's flat planner given perfect dynamics: on a
non-greedy task it lowers the distance it sees and parks (the end effector over the goal, the
cube left where it was); given the expert's manual subgoals one after another it is the ceiling.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from hwm.franka.env import NQ, NV, EnvParams, FrankaEnv

STATE_DIM = NQ + NV + 3
# metres one unit of gripper command counts for: the greedy probe's 5 cm let CEM's samples open the
# gripper mid-carry and drop the cube (pick_place_0, 16 samples); 20 cm keeps the subgoal's command
GRIPPER_M = 0.2


class FrankaDynamics:
    def __init__(self, p: EnvParams = EnvParams()):
        # the env's own QP, solved in numpy (hwm.franka.ik.box_qp): the same joint targets to the
        # solver's tolerance (6e-6 rad measured), a simulated step 3x cheaper than through cvxpy
        self.env = FrankaEnv(replace(p, ik=replace(p.ik, solver="active_set")), render=False)

    def state(self, qpos: np.ndarray, qvel: np.ndarray) -> torch.Tensor:
        """qpos (b, 18), qvel (b, ≥ 16) (a goal's zero velocity may come shaped like its qpos) -> z (b, 37)."""
        qpos, qvel = np.atleast_2d(qpos), np.atleast_2d(qvel)[:, :NV]
        ee = np.empty((len(qpos), 3))
        for i in range(len(qpos)):
            self.env.reset_to(qpos[i], qvel[i])
            ee[i] = self.env.ee
        return torch.as_tensor(np.c_[qpos, qvel, ee], dtype=torch.float32)

    def rollout(self, z0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """z0 (M, 37), actions (M, T, 4) -> the state after each action (M, T, 37)."""
        z = z0.detach().cpu().double().numpy()
        acts = actions.detach().cpu().double().numpy()
        out = np.empty((len(z), acts.shape[1], STATE_DIM))
        env = self.env
        for i in range(len(z)):
            env.reset_to(z[i, :NQ], z[i, NQ:NQ + NV])
            for t in range(acts.shape[1]):
                env.advance(acts[i, t])
                out[i, t] = np.r_[env.qpos, env.qvel, env.ee]
        return torch.as_tensor(out, dtype=torch.float32, device=z0.device)

    def reached(self, subgoal_qpos: np.ndarray, qpos: np.ndarray, tol_m: float = 0.015) -> bool:
        """A manual subgoal counts as reached when the end effector, the cube and the drawer are
        within `tol_m` of it and the gripper command is within 0.2 of its (CEM keeps a half-open
        command near 0.5 only to about ±0.1)."""
        s, q = np.asarray(subgoal_qpos, float), np.asarray(qpos, float)
        ee_s, ee_q = (self.state(x, np.zeros(NV))[0, NQ + NV:].numpy() for x in (s, q))
        return bool(np.linalg.norm(ee_q - ee_s) < tol_m and np.linalg.norm(q[9:12] - s[9:12]) < tol_m
                    and abs(q[16] - s[16]) < tol_m and abs(q[17] - s[17]) < 0.2)

    def close(self) -> None:
        self.env.close()


def state_distance(states: torch.Tensor, z_goal: torch.Tensor) -> torch.Tensor:
    """states (M, T, 37), z_goal (M, 37) -> (M, T) metres: end effector + cube centre + drawer + gripper × GRIPPER_M."""
    g = z_goal[:, None]
    ee = (states[..., NQ + NV:] - g[..., NQ + NV:]).norm(dim=-1)
    cube = (states[..., 9:12] - g[..., 9:12]).norm(dim=-1)
    return ee + cube + (states[..., 16] - g[..., 16]).abs() + GRIPPER_M * (states[..., 17] - g[..., 17]).abs()


def state_cost(states: torch.Tensor, z_goal: torch.Tensor) -> torch.Tensor:
    """(M,): the distance summed over every predicted step (the sooner, the cheaper)."""
    return state_distance(states, z_goal).sum(dim=1)
