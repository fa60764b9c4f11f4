"""Scripted experts: waypoints for the end effector and the gripper, followed by the env's own
action space (end-effector deltas through the IK), so their episodes are data the world model
can be trained on and their actions are what a planner would send.

Each expert is a list of phases; a phase moves the end effector toward a point (at most one unit
action a step) with a gripper command, and ends once the end effector is within `tolerance_m` of
the point (and, for `wait` steps more, held there: the fingers close slower than one step).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hwm.franka.env import FrankaEnv, cube_xy
from hwm.franka.scene import handle_position

CLEAR_Z = 0.15  # carrying height: the cube's bottom 8 cm above the table
GRASP_Z = 0.055  # the end-effector site when grasping the cube: fingertips 5 mm above the table
PLACE_Z = 0.058  # ... when placing: the held cube's bottom about 3 mm above the table
HANDLE_GRIP_Z = 0.028  # the site above the handle bar's axis when gripping it (tips below the bar)
HALF_OPEN = 0.5  # the gripper command for the handle: a finger 2 cm from the bar, clear of the drawer face


@dataclass
class Phase:
    target: np.ndarray  # end-effector point (world xyz)
    gripper: float  # command, 0 open … 1 closed
    wait: int = 0  # steps to hold once there
    tolerance_m: float = 0.004


class WaypointExpert:
    """Follow phases; `act(env) -> action (4,)`; `done` once the last phase is over.
    `subgoal_phases`: the phases whose start state is a manual subgoal (the paper's §5.1 control:
    e.g. the gripper at the cube, the cube grasped, the cube carried above the goal)."""

    def __init__(self, phases: list[Phase], subgoal_phases: tuple[int, ...] = ()):
        self.phases, self.index, self.held = phases, 0, 0
        self.subgoal_phases = subgoal_phases

    @property
    def done(self) -> bool:
        return self.index >= len(self.phases)

    def act(self, env: FrankaEnv) -> np.ndarray:
        while not self.done:
            ph = self.phases[self.index]
            there = np.linalg.norm(ph.target - env.ee) < ph.tolerance_m and abs(env.gripper - ph.gripper) < 1e-9
            if not there or self.held < ph.wait:
                self.held += int(there)
                move = np.clip((ph.target - env.ee) / env.p.max_step_m, -1.0, 1.0)
                return np.r_[move, np.clip(ph.gripper - env.gripper, -1.0, 1.0)]
            self.index, self.held = self.index + 1, 0
        return np.zeros(4)


def pick_place(qpos, goal_xy) -> WaypointExpert:
    """Above the cube, down, close, lift, above the goal, down, open, up."""
    c, g = cube_xy(qpos), np.asarray(goal_xy, float)
    return WaypointExpert([
        Phase(np.r_[c, CLEAR_Z], 0.0),
        Phase(np.r_[c, GRASP_Z], 0.0),
        Phase(np.r_[c, GRASP_Z], 1.0, wait=3),
        Phase(np.r_[c, CLEAR_Z], 1.0, tolerance_m=0.01),
        Phase(np.r_[g, CLEAR_Z], 1.0, tolerance_m=0.01),
        Phase(np.r_[g, PLACE_Z], 1.0),
        Phase(np.r_[g, PLACE_Z], 0.0, wait=3),
        Phase(np.r_[g, CLEAR_Z], 0.0, tolerance_m=0.01),
    ], subgoal_phases=(2, 3, 5, 6))  # at the cube open, grasped, carried above the goal, lowered onto it


def handle_approach(env: FrankaEnv) -> list[Phase]:
    """Above the handle (at the current opening), down, grip."""
    start = handle_position(env.p.scene, env.qpos[16])
    return [Phase(start + [0, 0, 0.1], HALF_OPEN),
            Phase(start + [0, 0, HANDLE_GRIP_Z], HALF_OPEN),
            Phase(start + [0, 0, HANDLE_GRIP_Z], 1.0, wait=3)]


def handle_slide(env: FrankaEnv, opening_to: float, release: bool = True) -> list[Phase]:
    """Slide the gripped handle to `opening_to`; with `release`, let go and go up 10 cm."""
    end = handle_position(env.p.scene, opening_to) + [0, 0, HANDLE_GRIP_Z]
    slide = [Phase(end, 1.0, tolerance_m=0.006)]
    if not release:
        return slide
    return slide + [Phase(end, HALF_OPEN, wait=1), Phase(end + [0, 0, 0.1 - HANDLE_GRIP_Z], HALF_OPEN, tolerance_m=0.01)]


def drawer(env: FrankaEnv, opening_to: float) -> WaypointExpert:
    """From the current opening: above the handle, down, grip, slide to `opening_to`, let go, up."""
    # above the handle, at it, gripped: straight at the handle, CEM caught the half-open fingers on the bar
    return WaypointExpert(handle_approach(env) + handle_slide(env, opening_to), subgoal_phases=(1, 2, 3))


def rollout(env: FrankaEnv, expert: WaypointExpert, max_steps: int, render: bool = False) -> dict:
    """Run an expert to its end (or max_steps): arrays of the states, end-effector points, measured
    actions and success per step, the first step that succeeded (-1: none), and the (qpos, qvel)
    where each of its `subgoal_phases` began (`subgoals`, in order; a phase not reached is absent)."""
    qpos, ee, actions, success, frames = [env.qpos], [env.ee], [], [], []
    entered = {}  # phase -> (qpos, qvel) where it began: the state its predecessor ended in
    for _ in range(max_steps):
        if expert.done:
            break
        before = expert.index
        action = expert.act(env)
        for phase in range(before + 1, expert.index + 1):
            entered.setdefault(phase, (env.qpos, env.qvel))
        obs, info = env.step(action, render=render)
        qpos.append(info["qpos"]), ee.append(info["ee"]), actions.append(info["action"]), success.append(info["success"])
        if render:
            frames.append(obs)
    hits = np.flatnonzero(success)
    return {"qpos": np.array(qpos), "ee": np.array(ee), "action": np.array(actions), "success": np.array(success),
            "first_success": int(hits[0]) + 1 if len(hits) else -1, "frames": frames,
            "subgoals": [entered[k] for k in expert.subgoal_phases if k in entered]}
