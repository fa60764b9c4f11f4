"""The simulated Franka family: the differential IK tracks and keeps its limits, a grasp survives a
lift, the success tests on hand-made states, the scripted experts solve their tasks, and the env is
deterministic (frames and states)."""
from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import cvxpy as cp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from hwm.franka import expert  # noqa: E402
from hwm.franka.env import HOME_Q, EnvParams, FrankaEnv, default_qpos, is_success  # noqa: E402
from hwm.franka.ik import FRANKA_VMAX, R_DOWN, SMOOTHSTEP_PEAK  # noqa: E402


@pytest.fixture(scope="module")
def env():
    with FrankaEnv(render=False) as e:
        yield e


def test_ik_tracks_a_target_point_and_keeps_joint_and_velocity_limits(env):
    env.reset_to(default_qpos())
    lo, hi = env.model.jnt_range[env.arm_qpos].T
    step_bound = FRANKA_VMAX * env.p.ik.ramp_s / SMOOTHSTEP_PEAK
    for target in ([0.55, 0.2, 0.1], [0.3, -0.3, 0.3], [0.6, -0.1, 0.06]):
        for _ in range(15):
            dq = env.joint_step(np.clip((np.asarray(target) - env.ee) / env.p.max_step_m, -1, 1).tolist() + [0.0])
            assert np.all(np.abs(dq) <= step_bound + 1e-9)
            q = env.data.qpos[env.arm_qpos]
            assert np.all(q + dq >= lo + env.p.ik.joint_margin - 1e-9) and np.all(q + dq <= hi - env.p.ik.joint_margin + 1e-9)
            env.step(np.r_[np.clip((np.asarray(target) - env.ee) / env.p.max_step_m, -1, 1), 0.0], render=False)
            assert np.all(np.abs(env.qvel[:7]) <= FRANKA_VMAX)  # the measured joint speed too
        assert np.linalg.norm(env.ee - target) < 0.003
        r = env.data.site_xmat[env.site].reshape(3, 3)
        assert np.degrees(np.arccos(np.clip(r[:, 2] @ R_DOWN[:, 2], -1, 1))) < 2.0  # still pointing down


def test_one_step_moves_the_end_effector_as_asked(env):
    env.reset_to(default_qpos())
    rng = np.random.default_rng(0)
    errors = []
    for _ in range(12):
        action = np.r_[rng.uniform(-1, 1, 3), 0.0]
        before = env.ee
        want = np.clip(before + env.p.max_step_m * action[:3], env.p.workspace_lo, env.p.workspace_hi)
        _, info = env.step(action, render=False)
        errors.append(np.linalg.norm(info["ee"] - want))
        # the recorded action is the measured change, in the command's units
        assert np.allclose(info["action"][:3] * env.p.max_step_m, info["ee"] - before)
    assert np.median(errors) < 0.005


def test_a_grasp_survives_a_lift(env):
    start = default_qpos()
    env.reset_to(start)
    cube = start[9:12]
    grasp = expert.WaypointExpert([
        expert.Phase(np.r_[cube[:2], expert.CLEAR_Z], 0.0), expert.Phase(np.r_[cube[:2], expert.GRASP_Z], 0.0),
        expert.Phase(np.r_[cube[:2], expert.GRASP_Z], 1.0, wait=3)])
    expert.rollout(env, grasp, 40)
    assert grasp.done
    offset = env.qpos[9:12] - env.ee
    for _ in range(6):  # up 15 cm and 10 cm sideways, at full speed
        env.step([0.3, 0.0, 1.0, 0.0], render=False)
    assert env.qpos[11] > cube[2] + 0.12  # the cube rose with the gripper ...
    assert np.linalg.norm(env.qpos[9:12] - env.ee - offset) < 0.01  # ... and stayed where it was held
    for _ in range(3):
        env.step([0.0, 0.0, 0.0, 0.0], render=False)
    assert env.qpos[11] > cube[2] + 0.12


def test_success_on_hand_made_states():
    p = EnvParams()
    goal = default_qpos(p, cube_xy=(0.5, -0.15))
    rest = np.zeros(16)
    on_pad = default_qpos(p, cube_xy=(0.51, -0.14))
    assert is_success(p, goal, on_pad, rest)
    above = on_pad.copy()
    above[11] += 0.05  # held above the pad
    assert not is_success(p, goal, above, rest)
    moving = rest.copy()
    moving[9] = 0.2  # still sliding
    assert not is_success(p, goal, on_pad, moving)
    assert not is_success(p, goal, default_qpos(p, cube_xy=(0.5, -0.22)), rest)  # 7 cm off
    held = on_pad.copy()
    held[17] = 1.0  # on the pad, the gripper still closed on it: not placed yet
    assert not is_success(p, goal, held, rest)
    opened, closed = EnvParams(task="drawer_open"), EnvParams(task="drawer_close")
    for opening, is_open, is_closed in ((0.0, False, True), (0.05, False, False), (0.15, True, False)):
        q = default_qpos(p, drawer=opening)
        assert is_success(opened, goal, q, rest) == is_open
        assert is_success(closed, goal, q, rest) == is_closed


@pytest.mark.parametrize("task", ["pick_place", "drawer_open", "drawer_close"])
def test_each_scripted_expert_solves_its_task(task):
    with FrankaEnv(EnvParams(task=task), render=False) as e:
        if task == "pick_place":
            start, goal = default_qpos(e.p), default_qpos(e.p, cube_xy=e.p.scene.pad_xy)
            e.reset_to(start)
            policy = expert.pick_place(start, e.p.scene.pad_xy)
        else:
            start = default_qpos(e.p, drawer=0.0 if task == "drawer_open" else 0.16)
            goal = default_qpos(e.p, drawer=0.16 if task == "drawer_open" else 0.0)
            e.reset_to(start)
            policy = expert.drawer(e, goal[16])
        e.set_goal(goal)
        assert not is_success(e.p, goal, start, np.zeros(16))
        out = expert.rollout(e, policy, 60)
        assert policy.done and out["first_success"] > 0 and out["success"][-1]
        if task == "pick_place":
            assert out["qpos"][:, 11].max() > 0.1  # carried, not pushed


def test_the_same_reset_and_actions_give_the_same_states_and_frames():
    actions = np.random.default_rng(3).uniform(-1, 1, (6, 4))
    runs = []
    for _ in range(2):
        with FrankaEnv(EnvParams(resolution=64)) as e:
            e.reset_to(default_qpos())
            runs.append([e.step(a) for a in actions])
    for (obs_a, info_a), (obs_b, info_b) in zip(*runs):
        assert np.array_equal(obs_a, obs_b) and obs_a.shape == (64, 64, 3)
        assert np.array_equal(info_a["qpos"], info_b["qpos"]) and np.array_equal(info_a["vel"], info_b["vel"])


def test_a_reset_to_a_recorded_state_continues_as_the_episode_did(env):
    actions = np.random.default_rng(4).uniform(-1, 1, (6, 4))
    env.reset_to(default_qpos())
    infos = [env.step(a, render=False)[1] for a in actions]
    env.reset_to(np.zeros(18) + default_qpos())  # something else in between
    env.reset_to(infos[2]["qpos"], infos[2]["vel"])
    for a, info in zip(actions[3:], infos[3:]):
        assert np.array_equal(env.step(a, render=False)[1]["qpos"], info["qpos"])


def test_the_cube_is_in_the_frame_and_the_arm_is_home():
    with FrankaEnv(EnvParams(resolution=64)) as e:
        img = e.reset_to(default_qpos())
        red = (img[..., 0] > 120) & (img[..., 1] < 70) & (img[..., 2] < 70)
        assert red.sum() >= 8
        assert np.allclose(e.ee, [0.4, 0.0, 0.25], atol=1e-3)
        assert np.array_equal(e.data.qpos[e.arm_qpos], HOME_Q)


def test_the_numpy_active_set_solves_the_ik_qp_as_cvxpy_does():
    """The planners' simulator solves the env's QP with hwm.franka.ik.box_qp: the same minimiser
    as cvxpy's (bounds active or not), and the same states along a random walk."""
    from dataclasses import replace

    from hwm.franka.ik import box_qp
    from hwm.franka.oracles import FrankaDynamics

    rng = np.random.default_rng(0)
    for _ in range(20):
        A = rng.normal(size=(7, 7))
        P, c = A @ A.T + 0.1 * np.eye(7), rng.normal(size=7) * 3
        lo, hi = -rng.uniform(0.05, 1, 7), rng.uniform(0.05, 1, 7)
        x = cp.Variable(7)
        cp.Problem(cp.Minimize(0.5 * cp.quad_form(x, P) + c @ x), [x >= lo, x <= hi]).solve(solver="CLARABEL")
        assert np.abs(box_qp(P, c, lo, hi) - x.value).max() < 1e-6
    p = EnvParams()
    with FrankaEnv(p, render=False) as env:
        sim = FrankaDynamics(p)
        z0 = sim.state(env.qpos, env.qvel)
        actions = rng.uniform(-1, 1, (1, 6, 4))
        predicted = sim.rollout(z0, torch.as_tensor(actions, dtype=torch.float32))[0].numpy()
        for t in range(6):
            env.advance(actions[0, t].astype(np.float32).astype(float))
            assert np.abs(predicted[t, 34:] - env.ee).max() < 1e-4  # metres: the same end effector
        assert sim.env.p == replace(p, ik=replace(p.ik, solver="active_set"))
        sim.close()
