"""The simulated Franka env (hwm.eval's `Env` interface) for pick-and-place and the drawer.

Action (4,) in [−1, 1]: the end effector's wanted displacement (dx, dy, dz) × `max_step_m`, and
the change of the gripper command (0 open … 1 closed). The paper's action is the 7-D end-effector
delta pose (position, extrinsic Euler angles, gripper: `a_k = p_{k+1} − p_k`); the three rotation
entries are dropped here because every task here is done with the gripper pointing down at a fixed
yaw (the cube is square, the handle straight), so the IK holds the orientation fixed
(`hwm.franka.ik`) and a rotation action would only add three dimensions a planner must learn to
leave at zero. Each step (`control_s` = 0.2 s) solves one differential-IK QP from the measured
joints and ramps the joint targets to the answer along a smoothstep; without a ramp a grasped cube
was thrown out of the gripper in every variant the feasibility probe tried.

The *recorded* action (`info["action"]`) is the measured change, as the paper records it: the end
effector's displacement / `max_step_m` and the gripper command's change (the command, not the
finger opening, is the gripper state: an opening blocked by a grasped cube is not a change).

State `qpos` (18,): arm joints (7), finger joints (2), cube position (3) and quaternion (4), drawer
opening (1), gripper command (1); `qvel` (16,): MuJoCo's velocities (arm 7, fingers 2, cube 6,
drawer 1). Each step starts from the measured state alone (its ramp starts at the measured joints),
so (qpos, qvel) resets exactly: the same reset and actions give the same states and frames.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from hwm.envbase import EnvBase
from hwm.franka.ik import R_DOWN, DiffIK, IKParams, rotation_error, smoothstep
from hwm.franka.scene import ARM_JOINTS, CAMERA, EE_SITE, SceneParams, build_model

# the arm's home: end effector at (0.4, 0, 0.25), pointing down, fingers closing along x (least squares
# on joints 2, 4, 6, 7 with 1, 3, 5 at zero)
HOME_Q = np.array([0.0, -0.3379, 0.0, -2.6501, 0.0, 0.7422, -1.5702])
FINGER_OPEN = 0.04  # each finger's travel (m): 8 cm between the pads fully open
TASKS = ("pick_place", "drawer_open", "drawer_close")
NQ, NV = 18, 16


@dataclass(frozen=True)
class EnvParams:
    task: str = "pick_place"
    resolution: int = 64
    control_s: float = 0.2  # one action
    max_step_m: float = 0.05  # displacement of a unit action (0.25 m/s)
    workspace_lo: tuple[float, float, float] = (0.2, -0.45, 0.055)  # the end effector's box; z: fingertips 5 mm above the table
    workspace_hi: tuple[float, float, float] = (0.75, 0.45, 0.45)
    place_radius: float = 0.03  # pick-and-place: cube centre within this xy distance of the goal's
    rest_height_tol: float = 0.005  # ... its centre within this of resting height (on the table, not held above it)
    rest_speed: float = 0.02  # ... and moving slower than this (m/s)
    drawer_open_m: float = 0.12  # drawer_open succeeds past this opening
    drawer_closed_m: float = 0.02  # drawer_close succeeds below it
    scene: SceneParams = field(default_factory=SceneParams)
    ik: IKParams = field(default_factory=IKParams)


def cube_xy(qpos) -> np.ndarray:
    """The point evaluation records: the cube's centre (x, y)."""
    return np.asarray(qpos)[..., 9:11]


def is_success(p: EnvParams, goal_qpos, qpos, qvel) -> bool:
    """Pick-and-place: the cube on the table (resting height, slow), released (gripper command
    under one half), within `place_radius` of the goal cube's xy. Drawer: opening past `drawer_open_m` / under `drawer_closed_m`."""
    qpos, qvel = np.asarray(qpos, float), np.asarray(qvel, float)
    if p.task == "pick_place":
        near = np.linalg.norm(cube_xy(qpos) - cube_xy(goal_qpos)) < p.place_radius
        resting = abs(qpos[11] - p.scene.cube_half) < p.rest_height_tol and np.linalg.norm(qvel[9:12]) < p.rest_speed
        released = qpos[17] < 0.5  # a cube still gripped on the pad is not placed (the planner could stop there)
        return bool(near and resting and released)
    if p.task == "drawer_open":
        return bool(qpos[16] > p.drawer_open_m)
    if p.task == "drawer_close":
        return bool(qpos[16] < p.drawer_closed_m)
    raise ValueError(f"unknown task {p.task!r}; one of {TASKS}")


def goal_distance(p: EnvParams, goal_qpos, qpos) -> float:
    """Metres to the goal: the cube's xy (pick-and-place) or the drawer's opening."""
    if p.task == "pick_place":
        return float(np.linalg.norm(cube_xy(qpos) - cube_xy(goal_qpos)))
    return float(abs(np.asarray(qpos)[16] - np.asarray(goal_qpos)[16]))


def default_qpos(p: EnvParams = EnvParams(), cube_xy=None, drawer: float = 0.0) -> np.ndarray:
    """Arm at home, gripper open, the cube resting at `cube_xy` (default: the scene's), drawer at `drawer`."""
    xy = p.scene.cube_xy if cube_xy is None else cube_xy
    return np.r_[HOME_Q, FINGER_OPEN, FINGER_OPEN, xy[0], xy[1], p.scene.cube_half, 1.0, 0.0, 0.0, 0.0, drawer, 0.0]


class FrankaEnv(EnvBase):
    """`reset_to`, `set_goal`, `step`, `render`, `render_at`; `step` returns (obs or None, info) with
    `qpos`, `vel` (= qvel), `xy` (the cube's), `distance`, `success`, `ee` and `action` (measured)."""

    xy_of = staticmethod(cube_xy)

    def __init__(self, p: EnvParams = EnvParams(), render: bool = True):
        if p.task not in TASKS:
            raise ValueError(f"unknown task {p.task!r}; one of {TASKS}")
        self.p = p
        self.model = build_model(p.scene)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.arm_qpos = np.array([m.joint(n).qposadr[0] for n in ARM_JOINTS])
        self.arm_dof = np.array([m.joint(n).dofadr[0] for n in ARM_JOINTS])
        self.site = m.site(EE_SITE).id
        self.pad = m.geom("pad").id
        self.substeps = int(round(p.control_s / m.opt.timestep))
        self.ramp_steps = int(round(p.ik.ramp_s / m.opt.timestep))
        self.ik = DiffIK(m.jnt_range[self.arm_qpos, 0], m.jnt_range[self.arm_qpos, 1], HOME_Q, p.ik)
        self._kinematics = mujoco.MjData(m)  # scratch: the IK's linearisation points
        self.gripper = 0.0  # the command: 0 open, 1 closed
        self._renderer = mujoco.Renderer(m, p.resolution, p.resolution) if render else None
        self.goal = default_qpos(p)
        self.reset_to(default_qpos(p))

    # -- state --

    @property
    def qpos(self) -> np.ndarray:
        return np.r_[self.data.qpos, self.gripper]

    @property
    def qvel(self) -> np.ndarray:
        return self.data.qvel.copy()

    @property
    def ee(self) -> np.ndarray:
        return self.data.site_xpos[self.site].copy()

    def reset_to(self, qpos, qvel=None) -> np.ndarray | None:
        """Set the full state (qpos (18,), qvel (16,) or None for rest); returns the observation."""
        qpos = np.asarray(qpos, float)
        if qpos.shape != (NQ,):
            raise ValueError(f"qpos must have {NQ} entries, got {qpos.shape}")
        d = self.data
        mujoco.mj_resetData(self.model, d)
        d.qpos[:] = qpos[:-1]
        d.qvel[:] = 0.0 if qvel is None or len(qvel) != NV else np.asarray(qvel, float)
        self.gripper = float(qpos[-1])
        d.ctrl[:7] = qpos[self.arm_qpos]
        d.ctrl[7:] = FINGER_OPEN * (1.0 - self.gripper)
        mujoco.mj_forward(self.model, d)
        return self.render() if self._renderer is not None else None

    def set_goal(self, goal_qpos) -> None:
        """The goal state; for pick-and-place the pad is drawn under the goal cube."""
        self.goal = np.asarray(goal_qpos, float).copy()
        if self.p.task == "pick_place":
            self.model.geom_pos[self.pad, :2] = cube_xy(self.goal)

    # -- dynamics --

    def joint_step(self, action) -> np.ndarray:
        """The IK's joint change dq for an action at the current state (`ik.iterations` Gauss-Newton
        QPs, each linearised where the last one ended; the arm itself does not move)."""
        m, d, k = self.model, self.data, self._kinematics
        a = np.clip(np.asarray(action, float), -1.0, 1.0)
        target = np.clip(self.ee + self.p.max_step_m * a[:3], self.p.workspace_lo, self.p.workspace_hi)
        q = d.qpos[self.arm_qpos].copy()
        dq = np.zeros_like(q)
        k.qpos[:] = d.qpos
        jac_pos, jac_rot = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        for _ in range(self.p.ik.iterations):
            k.qpos[self.arm_qpos] = q + dq
            mujoco.mj_kinematics(m, k)
            mujoco.mj_comPos(m, k)  # mj_jacSite reads the bodies' centres of mass
            mujoco.mj_jacSite(m, k, jac_pos, jac_rot, self.site)
            e_rot = rotation_error(k.site_xmat[self.site].reshape(3, 3), R_DOWN)
            e_pos = target - k.site_xpos[self.site]
            dq = dq + self.ik.solve(q, jac_pos[:, self.arm_dof], jac_rot[:, self.arm_dof], e_pos, e_rot, dq)
        return dq

    def advance(self, action) -> None:
        """One control step of physics: IK, then the arm and finger targets ramped (smoothstep)."""
        m, d = self.model, self.data
        dq = self.joint_step(action)
        q0 = d.qpos[self.arm_qpos].copy()
        g0 = self.gripper
        g1 = float(np.clip(g0 + np.clip(action[3], -1.0, 1.0), 0.0, 1.0))
        d.qacc_warmstart[:] = 0.0  # the solver's warm start is not in the state: a reset must match a continuation
        for i in range(self.substeps):
            s = smoothstep((i + 1) / self.ramp_steps)
            d.ctrl[:7] = q0 + s * dq
            d.ctrl[7:] = FINGER_OPEN * (1.0 - (g0 + s * (g1 - g0)))
            mujoco.mj_step(m, d)
        mujoco.mj_forward(m, d)  # mj_step leaves positions of its last integration out of the kinematics
        self.gripper = g1

    def step(self, action, render: bool = True) -> tuple[np.ndarray | None, dict]:
        ee0, g0 = self.ee, self.gripper
        self.advance(action)
        qpos, qvel = self.qpos, self.qvel
        measured = np.r_[(self.ee - ee0) / self.p.max_step_m, self.gripper - g0]
        info = {"qpos": qpos, "vel": qvel, "xy": cube_xy(qpos), "ee": self.ee, "action": measured,
                "distance": goal_distance(self.p, self.goal, qpos),
                "success": is_success(self.p, self.goal, qpos, qvel)}
        obs = self.render() if (render and self._renderer is not None) else None
        return obs, info

    # -- rendering --

    def render(self) -> np.ndarray:
        """RGB (S, S, 3) uint8 from the fixed camera."""
        self._renderer.update_scene(self.data, camera=CAMERA)
        return self._renderer.render().copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
