"""Closed-loop Franka evaluation: trials (hwm.franka.tasks) planned through hwm.eval.evaluate.

Every trial steps its own FrankaEnv for at most `max_steps` actions; success is tested where an
executed chunk of `k` actions ends (as the Push-T family tests it, after DINO-WM's MPC), the
any-step figure kept beside it as lenient. Results are `hwm-franka-results/1` JSON: the job's
method, budget and split, and one record per trial (its task and configuration kind included),
so the report can group them per task and per configuration.
"""
from __future__ import annotations

import json

import numpy as np
import torch

from hwm.eval import EvalTrial, evaluate, trial_seeds
from hwm.franka.env import EnvParams, FrankaEnv
from hwm.franka.tasks import TASKS, FrankaTrial
from hwm.planners.spec import SamplerSpec, build_sampler
from hwm.planners.subgoals import ScheduledSubgoalPlanner

RESULTS_FORMAT = "hwm-franka-results/1"
ACTION_DIM = 4


def family_trials(trials: list[FrankaTrial], family: str, max_per_config: int = 0) -> list[FrankaTrial]:
    """The trials of one task family (`pick_place`, or `drawer` for both drawer kinds), at most
    `max_per_config` of each configuration (0: all)."""
    mine = [t for t in trials if (t.kind == "pick_place") == (family == "pick_place")]
    if max_per_config:
        per: dict[str, list[FrankaTrial]] = {}
        for t in mine:
            per.setdefault(t.task, []).append(t)
        mine = [t for group in per.values() for t in group[:max_per_config]]
    if not mine:
        raise ValueError(f"the trials file holds no {family} trials; add its tasks to the franka_trials stage")
    return mine


def action_cem(spec: SamplerSpec, rollout, cost):
    """A sampler over the env's actions, each kept inside [-1, 1]."""
    return build_sampler(spec, rollout, cost, ACTION_DIM, lower=[-1.0] * ACTION_DIM, upper=[1.0] * ACTION_DIM)


def subgoal_planner(low, chosen: list[FrankaTrial], encode_states, reached, steps_per: int,
                    max_steps: int) -> ScheduledSubgoalPlanner:
    """`low` toward each trial's manual subgoals (its `via_qpos`, at most `steps_per` actions
    each), then the goal. encode_states(qpos (n, 18), qvel (n, 16)) -> latents (n, *S)."""
    states = [np.asarray(t.via_qpos, dtype=np.float64).reshape(-1, 18) for t in chosen]
    vels = [np.asarray(t.via_qvel, dtype=np.float64).reshape(-1, 16) for t in chosen]
    latents = [encode_states(q, v) if len(q) else torch.zeros(0) for q, v in zip(states, vels)]
    return ScheduledSubgoalPlanner(low, latents, states, reached, steps_per, max_steps)


def run_trials(chosen: list[FrankaTrial], planner, encode, seed: int, k: int, resolution: int | None,
               progress=None) -> list[dict]:
    """Every trial closed loop, planned together, each with its own planner seed drawn from `seed`.
    resolution: rendered frames for a learned encoder, None for the state-based rows."""
    trials = [EvalTrial(np.array(t.start_qpos), np.array(t.start_qvel), np.array(t.goal_qpos), seed=s, env_key=t.kind)
              for t, s in zip(chosen, trial_seeds(seed, len(chosen)))]
    envs: list[FrankaEnv] = []

    def make_env(trial):
        envs.append(FrankaEnv(EnvParams(task=trial.env_key, resolution=resolution or 64), render=resolution is not None))
        return envs[-1]

    res = evaluate(trials, make_env, encode, lambda a: a.detach().cpu().numpy(), planner, k=k,
                   render=resolution is not None, progress=progress, success_at="chunk")
    out = []
    for t, rec, env in zip(chosen, res.records, envs):
        q = env.qpos
        out.append({**rec, "task": t.task, "kind": t.kind, "config": "pick_place" if t.kind == "pick_place"
                    else ("drawer_at_handle" if TASKS[t.task].at_handle else "drawer_from_home"),
                    "trial_seed": t.seed, "final_cube_xyz": [float(x) for x in q[9:12]],
                    "final_drawer": float(q[16]), "expert_steps": t.expert_steps})
    return out


def results_json(method: str, budget: dict, params: dict, host: dict, split: str, trials_key: str, job_key: str,
                 max_steps: int, wall_s: float, records: list[dict]) -> tuple[str, dict]:
    """-> (results.json text, the job's one-line summary)."""
    doc = {"format": RESULTS_FORMAT, "method": method, "budget": budget, "params": params, "host": host,
           "split": split, "trials_key": trials_key, "job_key": job_key, "max_steps": max_steps,
           "eval_wall_s": wall_s, "trials": records}
    wins = sum(r["success"] for r in records)
    return json.dumps(doc), {"method": method, "split": split, "budget": budget, "n": len(records), "successes": wins,
                             "success_rate": wins / max(1, len(records)),
                             "successes_any_step": sum(r["success_any_step"] for r in records),
                             "planning_time_s_mean": float(np.mean([r["planning_time_s"] for r in records])),
                             "eval_wall_s": round(wall_s, 2)}
