"""Stage `franka_trials`: the Franka evaluation trials (hwm.franka.tasks) -> trials.json.

Per task configuration (10 pick-and-place start–goal pairs, 7 drawer tasks) `per_config` trials,
each the configuration's start with injected noise and, as its goal, the state the scripted
expert reaches from it; the expert's states where its subgoal phases began are the manual
subgoals (`via_qpos`). `split` picks the seeds' half (validation even, test odd): the two stages
never share a start. Format `hwm-franka-trials/1` (hwm/franka/tasks.py).
"""
from __future__ import annotations

from dataclasses import dataclass, field

from stages.api import JobContext


@dataclass
class Params:
    per_config: int = 10  # trials per task configuration (the paper: 10 per configuration)
    tasks: list[str] = field(default_factory=list)  # configurations (hwm.franka.tasks.TASKS names); empty: all 17
    split: str = "test"  # "validation" (choices) or "test" (tables)
    max_expert_steps: int = 80  # the expert's step limit when it makes a goal


def run(p: Params, ctx: JobContext) -> dict:
    import numpy as np

    from hwm.franka.env import FrankaEnv
    from hwm.franka.tasks import SPLITS, TASKS, save_trials, trials

    if p.split not in SPLITS:
        raise ValueError(f"split must be one of {list(SPLITS)}, got {p.split!r}")
    names = p.tasks or list(TASKS)
    unknown = [n for n in names if n not in TASKS]
    if unknown:
        raise ValueError(f"unknown Franka tasks {unknown}; known: {sorted(TASKS)}")
    rng = np.random.default_rng(ctx.seed)
    out, envs = [], {}
    try:
        for c, name in enumerate(names):
            task = TASKS[name]
            env = envs.setdefault(task.kind, FrankaEnv(task.params, render=False))
            out += trials(task, p.per_config, rng, p.split, env, p.max_expert_steps, first_id=len(out))
            ctx.progress((c + 1) / len(names), f"{name}: {p.per_config} trials")
    finally:
        for env in envs.values():
            env.close()
    failed = [t.task for t in out if not t.expert_success]
    if failed:
        raise RuntimeError(f"the scripted expert missed the goal of {len(failed)} trials ({sorted(set(failed))}): "
                           f"its goal state would not pass the success test; raise max_expert_steps")
    save_trials(ctx.out / "trials.json", out, meta={"split": p.split, "tasks": names, "per_config": p.per_config})
    return {"trials": len(out), "split": p.split, "configs": len(names),
            "expert_steps_max": max(t.expert_steps for t in out)}
