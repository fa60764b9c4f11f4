"""The Franka play data and tasks: a play episode is deterministic and records the measured
change, coverage sees moved cubes, every task's trial goal passes its own success test and its
start does not, the splits' seeds are disjoint, and the expert solves noisy starts."""
from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from hwm.franka import data, tasks  # noqa: E402
from hwm.franka.env import EnvParams, FrankaEnv  # noqa: E402


@pytest.fixture(scope="module")
def env():
    with FrankaEnv(EnvParams(resolution=64)) as e:
        yield e


def test_a_play_episode_is_deterministic_and_records_the_measured_change(env):
    a, b = (data.play_episode(env, np.random.default_rng(7), 20) for _ in range(2))
    for k in ("obs", "qpos", "qvel", "action", "command"):
        assert np.array_equal(a[k], b[k]), k
    assert a["obs"].shape == (21, 64, 64, 3) and a["obs"].dtype == np.uint8
    assert a["qpos"].shape == (21, 18) and a["qvel"].shape == (21, 16) and a["action"].shape == (20, 4)
    ee = []
    for q in a["qpos"]:
        env.reset_to(q.astype(float))
        ee.append(env.ee)
    ee = np.array(ee)
    assert np.allclose(a["action"][:, :3] * env.p.max_step_m, np.diff(ee, axis=0), atol=1e-5)
    assert np.allclose(a["action"][:, 3], np.diff(a["qpos"][:, 17]), atol=1e-6)
    assert not np.allclose(a["action"], a["command"])  # measured, not what was sent


@pytest.mark.parametrize("opening", [-0.0005, 0.2005])
def test_a_drawer_a_hair_past_either_end_still_gets_a_pull_and_a_push(env, opening):
    """The slide's contact lets the opening sit a hair outside [0, travel]; drawing the push's or
    the pull's end between it and the limit failed a data shard (numpy: high - low < 0)."""
    q = env.qpos
    q[16] = opening
    env.reset_to(q)
    env.data.qpos[16] = opening  # where the contact solver leaves it, not where a reset settles it
    for name in ("pull", "push"):
        (target, _, _), = data._waypoints(env, name, np.random.default_rng(0))
        assert np.isfinite(target).all()


def test_coverage_sees_a_moved_cube_in_a_handful_of_episodes(env):
    q = np.stack([data.play_episode(env, np.random.default_rng(i), 50)["qpos"] for i in range(5)])
    c = data.coverage(q)
    assert c["moved_episodes"] > 0 and c["cube_xy_cells"] > 0
    assert abs(sum(c["drawer_hist"]) - 1) < 1e-6


def test_coverage_on_hand_made_states():
    still = np.tile(tasks.TASKS["pick_place_0"].nominal_goal(), (2, 4, 1))  # 2 episodes, 4 states
    still[1, 2:, 9] += 0.1  # the second episode's cube moves 10 cm in x ...
    still[1, 3, 11] += 0.05  # ... and is lifted 5 cm
    c = data.coverage(still)
    assert c["moved_episodes"] == 0.5 and c["lifted_episodes"] == 0.5 and c["cube_xy_cells"] == 2 / 64


@pytest.fixture(scope="module")
def sim():
    with FrankaEnv(render=False) as e:
        yield e


@pytest.mark.parametrize("name", list(tasks.TASKS))
def test_each_task_trial_goal_is_a_success_state_and_its_start_is_not(sim, name):
    task = tasks.TASKS[name]
    (trial,) = tasks.trials(task, 1, np.random.default_rng(0), env=sim)
    assert task.success(trial.goal_qpos, trial.goal_qpos, trial.goal_qvel)
    assert not task.success(trial.goal_qpos, trial.start_qpos, trial.start_qvel)
    sim.reset_to(trial.start_qpos, trial.start_qvel)  # a trial's start state is one the env takes
    assert np.allclose(sim.qpos, trial.start_qpos)


def test_validation_and_test_trials_come_from_disjoint_seeds(sim):
    rng = np.random.default_rng(0)
    val = {tasks.split_seed(rng, "validation") for _ in range(500)}
    test = {tasks.split_seed(rng, "test") for _ in range(500)}
    assert val.isdisjoint(test)
    v, t = (tasks.trials("drawer_0", 2, np.random.default_rng(0), split=s, env=sim) for s in tasks.SPLITS)
    assert {x.split for x in v} == {"validation"} and {x.split for x in t} == {"test"}
    assert {x.seed for x in v}.isdisjoint({x.seed for x in t})
    assert v[0].start_qpos != t[0].start_qpos  # the same rng, other starts
    with pytest.raises(ValueError):
        tasks.split_seed(rng, "train")


@pytest.mark.parametrize("name", ["pick_place_1", "drawer_3"])
def test_the_expert_solves_noisy_starts(sim, name):
    task = tasks.TASKS[name]
    trs = tasks.trials(task, 2, np.random.default_rng(5), env=sim)
    for tr in trs:
        offset = np.abs(np.array(tr.start_qpos[9:11]) - task.cube_xy)
        assert 0 < offset.max() <= 0.003  # noise injected, a few mm
        assert tr.expert_success
        assert task.success(task.nominal_goal(), tr.goal_qpos, tr.goal_qvel)
    assert trs[0].start_qpos != trs[1].start_qpos
