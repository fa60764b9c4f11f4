"""A greedy one-step planner on the true simulator: the probe of which tasks are non-greedy.

Each step samples random actions, simulates each one step from the current state and takes the
one whose next state is closest to the goal state; a task it solves admits a path along which the
distance to the goal never has to rise (greedy), one it fails needs a detour (non-greedy). The
distance is the end effector's and the cube's (and the drawer's) Euclidean distance in metres, a
stand-in for the latent goal-matching cost of the paper's planners, plus the gripper command's
difference × 5 cm (without it a tie in position leaves the gripper to chance).
"""
from __future__ import annotations

import numpy as np

from hwm.franka.env import FrankaEnv

GRIPPER_M = 0.05  # metres one unit of gripper command counts for


def state_distance(ee, qpos, goal_ee, goal_qpos) -> float:
    """End effector + cube centre + drawer opening (m) + gripper command × GRIPPER_M."""
    q, g = np.asarray(qpos), np.asarray(goal_qpos)
    return float(np.linalg.norm(np.asarray(ee) - goal_ee) + np.linalg.norm(q[9:12] - g[9:12])
                 + abs(q[16] - g[16]) + GRIPPER_M * abs(q[17] - g[17]))


def goal_ee(env: FrankaEnv, goal_qpos) -> np.ndarray:
    """The end-effector point of a goal state (the env's state is put back)."""
    q0, v0 = env.qpos, env.qvel
    env.reset_to(goal_qpos)
    ee = env.ee
    env.reset_to(q0, v0)
    return ee


def greedy_rollout(env: FrankaEnv, start_qpos, start_qvel, goal_qpos, success, steps: int, samples: int,
                   rng: np.random.Generator) -> dict:
    """Run the greedy planner `steps` steps from the start (`samples` uniform actions plus the
    zero action per step); `success(qpos, qvel) -> bool`. Returns the distance per step, whether
    and when it succeeded."""
    target = goal_ee(env, goal_qpos)
    env.reset_to(start_qpos, start_qvel)
    dist = [state_distance(env.ee, env.qpos, target, goal_qpos)]
    first = -1
    for t in range(steps):
        q, v = env.qpos, env.qvel
        candidates = np.vstack([np.zeros(4), rng.uniform(-1.0, 1.0, (samples, 4))])
        scores = []
        for a in candidates:
            env.reset_to(q, v)
            env.advance(a)
            scores.append(state_distance(env.ee, env.qpos, target, goal_qpos))
        env.reset_to(q, v)
        env.advance(candidates[int(np.argmin(scores))])  # deterministic: the same next state as scored
        dist.append(min(scores))
        if first < 0 and success(env.qpos, env.qvel):
            first = t + 1
            break
    return {"distance": np.array(dist), "first_success": first, "success": first > 0}
