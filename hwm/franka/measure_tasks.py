"""Measurements of the play data and the tasks, printed (docs/experiments.md, 2026-12-25, issue 28):

    MUJOCO_GL=egl python -m hwm.franka.measure_tasks play [episodes] [steps]   # s per step, coverage
    MUJOCO_GL=egl python -m hwm.franka.measure_tasks experts [n]                # expert from noisy starts
    MUJOCO_GL=egl python -m hwm.franka.measure_tasks greedy [samples] TASK...   # the greedy probe
"""
from __future__ import annotations

import sys
import time

import numpy as np

from hwm.franka import data, expert, greedy, tasks
from hwm.franka.env import EnvParams, FrankaEnv


def play(episodes: int = 20, steps: int = 60) -> None:
    with FrankaEnv(EnvParams(resolution=64)) as env:
        t = time.perf_counter()
        eps = [data.play_episode(env, np.random.default_rng(i), steps) for i in range(episodes)]
        per_step = (time.perf_counter() - t) / (episodes * steps)
    q = np.stack([e["qpos"] for e in eps])
    miss = np.concatenate([np.abs(e["action"][:, :3] - e["command"][:, :3]).ravel() for e in eps])
    print(f"play: {episodes} episodes x {steps} steps, {per_step * 1e3:.1f} ms per step (IK, physics, 64 px frame)")
    print(f"coverage: {data.coverage(q)}")
    print(f"|measured - commanded| per axis (unit actions): median {np.median(miss):.3f}, p90 {np.percentile(miss, 90):.3f}")


def experts(n: int = 5) -> None:
    """Per task: the expert's success from n noisy validation starts, its steps, and how far the
    distance to the goal state rises above its start value along the expert's path."""
    with FrankaEnv(render=False) as env:
        for name, task in tasks.TASKS.items():
            t = time.perf_counter()
            trs = tasks.trials(task, n, np.random.default_rng(1), env=env)
            rises = [path_rise(env, task, tr) for tr in trs]
            print(f"{name}: expert {sum(tr.expert_success for tr in trs)}/{n}, steps {[tr.expert_steps for tr in trs]}, "
                  f"rise of the distance to the goal along the expert (m) max {max(rises):.3f} min {min(rises):.3f} "
                  f"({time.perf_counter() - t:.1f} s)")


def path_rise(env: FrankaEnv, task: tasks.Task, trial: tasks.FrankaTrial) -> float:
    """The largest rise of d(s_t, goal) above its running minimum along the expert from the
    trial's start (> 0: the expert's path must move away from the goal state for a while)."""
    target = greedy.goal_ee(env, trial.goal_qpos)
    env.reset_to(trial.start_qpos, trial.start_qvel)
    out = expert.rollout(env, tasks.expert_for(env, task), 80)
    d = np.array([greedy.state_distance(ee, q, target, trial.goal_qpos) for ee, q in zip(out["ee"], out["qpos"])])
    return float(np.max(d - np.minimum.accumulate(d)))


def probe(samples: int, names: list[str]) -> None:
    with FrankaEnv(render=False) as env:
        for name in names:
            task = tasks.TASKS[name]
            tr = tasks.trials(task, 1, np.random.default_rng(2), env=env)[0]
            t = time.perf_counter()
            out = greedy.greedy_rollout(env, tr.start_qpos, tr.start_qvel, tr.goal_qpos,
                                        lambda q, v: task.success(tr.goal_qpos, q, v),
                                        steps=tr.expert_steps + 10, samples=samples, rng=np.random.default_rng(0))
            d = out["distance"]
            print(f"greedy {name} ({samples} samples, {len(d) - 1} steps): success {out['success']} at {out['first_success']}, "
                  f"distance {d[0]:.3f} -> min {d.min():.3f} -> last {d[-1]:.3f} m; at the end drawer {env.qpos[16]:.3f} m "
                  f"(goal {tr.goal_qpos[16]:.3f}), cube moved {np.linalg.norm(env.qpos[9:11] - tr.start_qpos[9:11]):.3f} m, "
                  f"end effector {env.ee.round(3).tolist()} ({time.perf_counter() - t:.1f} s)")


def main(argv: list[str]) -> None:
    if argv and argv[0] == "play":
        play(*map(int, argv[1:3]))
    elif argv and argv[0] == "experts":
        experts(*map(int, argv[1:2]))
    elif argv and argv[0] == "greedy":
        probe(int(argv[1]), argv[2:])
    else:
        raise SystemExit(__doc__)


if __name__ == "__main__":
    main(sys.argv[1:])
