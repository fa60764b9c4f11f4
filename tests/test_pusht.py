"""Push-T environment (issue 16): physics, rendering determinism, DINO-WM's success test."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hwm.pusht.env import PushTEnv, angle_difference, is_success

START = [150.0, 315.0, 256.0, 300.0, 0.0]  # agent left of the T's bar, level with it


def test_the_block_moves_only_while_the_agent_pushes_it():
    env = PushTEnv(render=False)
    env.reset_to(START)
    for _ in range(10):
        _, info = env.step([0.3, 0.0])
    pushed = info["qpos"]
    assert pushed[2] - START[2] > 40 and abs(pushed[3] - START[3]) < 40  # pushed along +x
    for _ in range(5):  # back off: quasi-static, the block stops when contact ends
        _, info = env.step([-0.3, 0.0])
    assert np.abs(info["qpos"][2:4] - pushed[2:4]).max() < 2.0 and info["qpos"][0] < pushed[0] - 30
    env.reset_to([100.0, 100.0, 256.0, 300.0, 0.0])  # far from the block: it never moves
    for _ in range(10):
        _, info = env.step([0.2, 0.1])
    assert info["qpos"][2:] == pytest.approx([256.0, 300.0, 0.0], abs=1e-9)


def _reference_agent_path(start_xy, actions, sim_hz=100, control_hz=10, k_p=100.0, k_v=20.0, scale=100.0):
    """The reference env's agent (DINO-WM / gym-pusht ``step``), written out: a kinematic circle whose
    velocity follows k_p (target - position) + k_v (0 - velocity), target = position + scale · action,
    neither clipped; no block in its space (the block is far from this path)."""
    import pymunk

    space = pymunk.Space()
    agent = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
    agent.position = tuple(start_xy)
    space.add(agent, pymunk.Circle(agent, 15))
    for a, b in ((5, 506), (5, 5)), ((5, 5), (506, 5)), ((506, 5), (506, 506)), ((5, 506), (506, 506)):
        space.add(pymunk.Segment(space.static_body, a, b, 2))
    path = []
    for act in actions:
        target = agent.position + pymunk.Vec2d(*act) * scale
        for _ in range(sim_hz // control_hz):
            agent.velocity += (k_p * (target - agent.position) + k_v * (pymunk.Vec2d(0, 0) - agent.velocity)) / sim_hz
            space.step(1.0 / sim_hz)
        path.append(tuple(agent.position))
    return np.array(path)


def test_reference_style_actions_near_a_wall_replay_as_the_reference_does():
    """A target past the wall, and an action outside [-1, 1]: the reference clips neither, so its agent
    (kinematic) passes the wall; an earlier hwm clip to the table held it at x = 22 and diverged."""
    actions = [(-0.6, 0.0)] * 4 + [(-1.5, 0.2)] + [(0.9, 0.0)] * 3
    env = PushTEnv(render=False)
    env.reset_to([40.0, 256.0, 300.0, 300.0, 0.0])
    path = np.array([env.step(a)[1]["qpos"][:2] for a in actions])
    np.testing.assert_allclose(path, _reference_agent_path((40.0, 256.0), actions), atol=1e-6)
    assert path[:5, 0].min() < 0  # past the left wall (x = 5), where a clip to the table would stop it


def test_advance_through_chipmunk_handles_matches_pymunks_public_step():
    """env.advance calls chipmunk through pymunk's cffi handles (speed); the same pushes stepped
    through pymunk's public Space.step and Body properties give the same states, bit for bit."""
    from hwm.pusht import env as E

    rng = np.random.default_rng(0)
    actions = np.c_[rng.uniform(0.1, 0.4, 40), rng.uniform(-0.3, 0.3, 40)]  # pushes the T along +x
    fast, public = PushTEnv(render=False), PushTEnv(render=False)
    for env in (fast, public):
        env.reset_to(START)
    fast.advance(actions)
    agent, dt = public.agent, 1.0 / E.SIM_HZ
    for ax, ay in actions:
        target = (agent.position[0] + E.ACTION_SCALE * ax, agent.position[1] + E.ACTION_SCALE * ay)
        for _ in range(E.SIM_HZ // E.CONTROL_HZ):
            vx, vy = agent.velocity
            agent.velocity = (vx + (E.K_P * (target[0] - agent.position[0]) - E.K_V * vx) * dt,
                              vy + (E.K_P * (target[1] - agent.position[1]) - E.K_V * vy) * dt)
            public.space.step(dt)
    assert fast.qpos[2] - START[2] > 40  # the block was pushed: contacts were solved
    assert fast.qpos.tolist() == public.qpos.tolist() and fast.qvel.tolist() == public.qvel.tolist()


def test_same_actions_give_the_same_states_and_frames():
    actions = np.random.default_rng(0).uniform(-0.5, 0.5, size=(15, 2))
    runs = []
    for _ in range(2):
        env = PushTEnv(resolution=64)
        frames = [env.reset_to(START)]
        for a in actions:
            obs, info = env.step(a)
            frames.append(obs)
        runs.append((np.stack(frames), info["qpos"]))
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])
    assert runs[0][0].shape == (16, 64, 64, 3) and runs[0][0].dtype == np.uint8


def test_the_frame_shows_agent_and_block_where_the_state_puts_them():
    env = PushTEnv(resolution=128)
    img = env.reset_to([100.0, 400.0, 300.0, 150.0, 0.0]).astype(int)
    blue = (img[..., 2] > 200) & (img[..., 0] < 120)  # the agent (RoyalBlue)
    b_r = img[..., 2] - img[..., 0]
    grey = (b_r >= 25) & (b_r <= 45) & (img[..., 0] >= 110) & (img[..., 0] <= 150)  # the block (slate grey)
    ys, xs = np.nonzero(blue)
    assert np.hypot(xs.mean() - 100 / 4, ys.mean() - 400 / 4) < 1.5
    ys, xs = np.nonzero(grey)
    # the T at angle 0: bar across x 240..360, y 150..180; stem x 285..315 down to y 270 (table units)
    assert 240 / 4 - 1 <= xs.min() and xs.max() <= 360 / 4 + 1 and 150 / 4 - 1 <= ys.min() and ys.max() <= 270 / 4 + 1
    assert env.render_at([400.0, 100.0, 100.0, 300.0, 1.0]).shape == (128, 128, 3)
    assert env.qpos == pytest.approx([100.0, 400.0, 300.0, 150.0, 0.0])  # render_at restores the state


def test_success_is_dino_wms_test():
    goal = np.array([200.0, 200.0, 300.0, 300.0, 0.1])
    assert is_success(goal, goal)
    assert is_success(goal, goal + [0, 0, 19.9, 0, 0]) and not is_success(goal, goal + [0, 0, 20.1, 0, 0])
    assert not is_success(goal, goal + [12, 0, 12, 12, 0])  # one norm over agent and block: sqrt(432) > 20
    assert is_success(goal, goal + [0, 0, 0, 0, math.pi / 9 - 1e-3]) and not is_success(goal, goal + [0, 0, 0, 0, math.pi / 9 + 1e-3])
    assert is_success([0, 0, 0, 0, 0.05], [0, 0, 0, 0, 2 * math.pi - 0.05])  # angles wrap
    assert angle_difference(0.1, 2 * math.pi + 0.1) == pytest.approx(0.0)
    env = PushTEnv(render=False)
    env.set_goal(goal)
    env.reset_to(goal)
    assert env.step([0.0, 0.0])[1]["success"]


def test_outline_points_lie_on_the_t_with_outward_normals():
    from hwm.pusht.data import _inside_t, outline_point

    env = PushTEnv(render=False)
    env.reset_to([100.0, 100.0, 250.0, 260.0, 0.7])
    rng = np.random.default_rng(0)
    for _ in range(50):
        p, n = outline_point(env, rng)
        assert abs(np.linalg.norm(n) - 1) < 1e-9
        assert _inside_t(env, p - 2 * n) and not _inside_t(env, p + 2 * n)


def test_scripted_episodes_push_the_block_through_varied_poses():
    from hwm.pusht.data import coverage, scripted_episode

    env = PushTEnv(resolution=32)
    rng = np.random.default_rng(1)
    eps = [scripted_episode(env, rng, steps=60) for _ in range(6)]
    e = eps[0]
    assert e["obs"].shape == (61, 32, 32, 3) and e["qpos"].shape == (61, 5) and e["action"].shape == (60, 2)
    assert np.abs(e["action"]).max() <= 1.0
    cov = coverage(np.stack([x["qpos"] for x in eps]))
    assert cov["block_moved_steps"] > 0.2 and cov["block_angle_sectors"] >= 0.5
    # replaying the recorded actions from the recorded start reproduces the episode
    env.reset_to(e["qpos"][0], e["qvel"][0])
    for a in e["action"]:
        _, info = env.step(a, render=False)
    assert info["qpos"] == pytest.approx(e["qpos"][-1].astype(float), abs=1e-2)


def test_trials_pair_states_d_steps_apart_and_round_trip(tmp_path):
    from hwm.pusht.data import scripted_episode
    from hwm.pusht.trials import PushTTrialsError, load_trials, sample_trials, save_trials

    env = PushTEnv(resolution=8)
    rng = np.random.default_rng(2)
    eps = [scripted_episode(env, rng, steps=80) for _ in range(3)]
    qpos, qvel = np.stack([e["qpos"] for e in eps]), np.stack([e["qvel"] for e in eps])
    trials = sample_trials(qpos, qvel, per_distance=4, seed=0, distances=(10, 25))
    assert [t.d for t in trials] == [10] * 4 + [25] * 4
    for t in trials:  # the goal is the same trajectory's state d steps later
        e, step = next((e, s) for e in range(3) for s in range(81 - t.d)
                       if np.allclose(qpos[e, s], t.start_qpos) and np.allclose(qpos[e, s + t.d], t.goal_qpos))
        assert e is not None and step is not None
    save_trials(tmp_path / "t.json", trials)
    assert load_trials(tmp_path / "t.json") == trials
    doc = (tmp_path / "t.json").read_text()
    for bad, words in ((doc.replace('"d": 10', '"d": NaN', 1), "not a number"),
                       (doc.replace("hwm-pusht-trials/1", "hwm-maze-trials/1"), "format"),
                       (doc.replace('"start_qvel": [', '"start_qvel": [1, ', 1), "list of 2 numbers")):
        (tmp_path / "bad.json").write_text(bad)
        with pytest.raises(PushTTrialsError, match=words):
            load_trials(tmp_path / "bad.json")
    listed = json.loads(doc)  # a trial that is not an object, and demonstration subgoals that are not a list
    for bad_trial, words in (([1, 2], "expected an object"), ({**listed["trials"][0], "via_qpos": 3}, "via_qpos must be a list"),
                             ({**listed["trials"][0], "via_qpos": [[1, 2]]}, "list of 5 numbers")):
        (tmp_path / "bad.json").write_text(json.dumps({**listed, "trials": [bad_trial]}))
        with pytest.raises(PushTTrialsError, match=words):
            load_trials(tmp_path / "bad.json")
    with pytest.raises(PushTTrialsError, match="longer"):
        sample_trials(qpos, qvel, 1, seed=0, distances=(100,))


def test_cem_with_the_simulator_reaches_a_near_goal():
    """The ceiling row's machinery: CEM on the true dynamics with DINO-WM's success terms as cost."""
    import torch

    from hwm.planners.cem import CEM, CEMConfig
    from hwm.pusht.oracles import PushTDynamics, state_cost

    env = PushTEnv(render=False)
    env.reset_to(START)
    for _ in range(8):  # the goal: where eight pushes to the right leave agent and block
        env.step([0.15, 0.0])
    goal = env.qpos
    assert np.linalg.norm(goal[2:4] - START[2:4]) > 15  # the block has to be moved
    sim = PushTDynamics(frameskip=2)
    planner = CEM(sim.rollout, state_cost, CEMConfig(samples=48, horizon=4, action_dim=4, elites=6, iterations=3,
                                                     init_std=0.2, lower=[-1.0] * 4, upper=[1.0] * 4))
    planner.reset([0])
    env.reset_to(START)
    env.set_goal(goal)
    z_goal = sim.state(goal, np.zeros(2))
    reached = False
    for _ in range(10):
        plan = planner.plan(sim.state(env.qpos, env.qvel), z_goal)[0, 0].numpy().reshape(2, 2)
        for a in plan:
            reached = reached or env.step(a)[1]["success"]
        planner.advance(1)
        if reached:
            break
    assert reached
    assert float(state_cost(sim.state(goal, np.zeros(2))[:, None], z_goal)) == 0.0
    assert torch.is_tensor(sim.rollout(z_goal, torch.zeros(1, 3, 4))) and sim.rollout(z_goal, torch.zeros(1, 3, 4)).shape == (1, 3, 7)


def test_a_reset_state_steps_as_in_a_fresh_env_whatever_came_before():
    """pymunk keeps a contact's position correction in the body until its next step: without a fresh
    block at reset, a block reset after a push moved on its own (0.02-0.05 units)."""
    env = PushTEnv(render=False)
    env.reset_to(START)
    for _ in range(6):
        env.step([0.3, 0.05])  # pushing: the block is in contact at the last step
    start = [250.0, 430.0, 143.2, 384.6, 1.96]  # agent clear of the block
    env.reset_to(start)
    fresh = PushTEnv(render=False)
    fresh.reset_to(start)
    a, b = env.step([-0.1, 0.0])[1]["qpos"], fresh.step([-0.1, 0.0])[1]["qpos"]
    assert np.array_equal(a, b) and np.array_equal(a[2:], start[2:])
