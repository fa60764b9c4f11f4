"""Flat and hierarchical CEM over the learned Push-T world models, the demonstration-subgoal
ladder row (any world model), closed-loop runs of a set of trials judged as DINO-WM judges them,
and the per-trial records the Push-T results schema (hwm.pusht.results) keeps."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from hwm.pusht.results import PushTTrialRecord
from hwm.pusht.env import PushTEnv, is_success
from hwm.eval import EvalTrial, evaluate, trial_seeds
from hwm.planners.frameskip import Frameskip
from hwm.planners.hierarchical import FlatPlanner, HierarchicalConfig, HierarchicalPlanner
from hwm.planners.macro import macro_cem
from hwm.planners.spec import SamplerSpec, build_sampler
from hwm.planners.subgoals import ScheduledSubgoalPlanner


@dataclass(frozen=True)
class PushTPlannerSpec:
    """What the learned Push-T planners are built from (stages/pusht/plan.py maps its Params onto it)."""

    low: SamplerSpec  # the low level's CEM (actions in [-1, 1])
    high: SamplerSpec | None = None  # hierarchical: the high level's CEM over macro-actions
    hl_stride: int = 11  # env steps per macro-step
    hl_every: int = 10  # replan the high level every N env steps
    frameskip: int = 5  # env actions per planned step


def low_level_cem(spec: SamplerSpec, rollout, cost, action_dim: int, box=None):
    """A level over env actions: each of them kept inside [-1, 1] (the reference's action box), or
    inside a learned model's `box` (2, 2): where its training data has actions (PushTWM.action_box)."""
    box = [[-1.0] * action_dim, [1.0] * action_dim] if box is None else box
    reps = action_dim // len(box[0])  # one box per env action of a planned step (frameskip)
    return build_sampler(spec, rollout, cost, action_dim, lower=list(box[0]) * reps, upper=list(box[1]) * reps)


def demo_subgoal_planner(low, chosen, encode_states, budget_mult: float, frameskip: int,
                         max_steps: int) -> Frameskip:
    """The ladder's perfect high level: `low` toward each trial's demonstration states (`via_qpos`,
    `via_every` env steps apart), `budget_mult` × `via_every` env steps each, then the goal.
    encode_states: qpos (n, 5) -> latents (n, *S) at zero velocity, as the goal is encoded."""
    if not all(t.via_every for t in chosen):
        raise ValueError("the trials hold no demonstration subgoals (via_qpos); draw them with pusht_trials' via_every > 0")
    states = [np.asarray(t.via_qpos, dtype=np.float64).reshape(-1, 5) for t in chosen]
    latents = [encode_states(s) if len(s) else torch.zeros(0) for s in states]
    steps_per = int(round(budget_mult * chosen[0].via_every))
    return Frameskip(ScheduledSubgoalPlanner(low, latents, states, is_success, steps_per, max_steps), frameskip)


def build_learned_planner(low, high, spec: PushTPlannerSpec, max_steps: int) -> Frameskip:
    """low: hwm.pusht.wm.PushTWM; high: hwm.pusht.highlevel.PushTHWM or None (flat).
    -> a planner in env steps (hwm.eval's interface)."""
    low_cem = low_level_cem(spec.low, low.rollout, low.cost, low.cfg.step_action_dim, low.action_box.tolist())
    if high is None:
        return Frameskip(FlatPlanner(low_cem, max_steps=max_steps), spec.frameskip)
    high_cem = macro_cem(spec.high, high, low.cost)
    horizon = spec.high.horizon
    cfg = HierarchicalConfig(stride=spec.hl_stride, hl_horizon_max=horizon, hl_horizon_min=1,
                             final_flat_steps=max(0, max_steps - spec.hl_stride * horizon), hl_every=spec.hl_every)
    planner = HierarchicalPlanner(high_cem, low_cem, high.rollout, cfg)
    planner.max_steps = max_steps  # the same env-step budget as the flat planner
    return Frameskip(planner, spec.frameskip)


def trial_records(chosen, res, envs) -> list[PushTTrialRecord]:
    """chosen: hwm.pusht.trials trials; res: hwm.eval.EvalResult; envs: each trial's env at its end."""
    records = []
    for i, (t, r) in enumerate(zip(chosen, res.records)):
        path = res.xy[i, : r["steps"] + 1]
        records.append(PushTTrialRecord(
            trial=t.id, d=t.d, start_qpos=tuple(t.start_qpos), goal_qpos=tuple(t.goal_qpos),
            final_qpos=tuple(float(v) for v in envs[i].qpos), success=r["success"], success_any_step=r["success_any_step"],
            steps_to_success=r["steps_to_success"], steps=r["steps"], final_distance=r["final_distance"],
            planning_time_s=r["planning_time_s"], seed=r["seed"],
            block_xy=[tuple(round(float(v), 2) for v in xy) for xy in path]))
    return records


def env_actions(actions: torch.Tensor) -> np.ndarray:
    """Planned env actions (b, k, 2) -> numpy, as they are: the reference clips neither the action nor
    the agent's target (CEM keeps its own samples inside [-1, 1])."""
    return actions.detach().cpu().numpy()


def run_trials(chosen, planner, encode, seed: int, frameskip: int, resolution: int | None, progress=None):
    """Every trial closed loop, planned together (hwm.eval.evaluate), each with its own planner seed
    drawn from `seed`; success tested where an executed chunk of `frameskip` env steps ends, as
    DINO-WM's MPC tests it (a pass inside a chunk is kept as the lenient `success_any_step`).
    resolution: rendered frames for a learned encoder, None for state-based planners.
    -> (per-trial records, hwm.eval.EvalResult)."""
    trials = [EvalTrial(np.array(t.start_qpos), np.array(t.start_qvel), np.array(t.goal_qpos), seed=s)
              for t, s in zip(chosen, trial_seeds(seed, len(chosen)))]
    envs = []  # kept to read each trial's final state

    def make_env(trial):
        envs.append(PushTEnv(resolution=resolution or 96, render=resolution is not None))
        return envs[-1]

    res = evaluate(trials, make_env, encode, env_actions, planner, k=frameskip, render=resolution is not None,
                   progress=progress, success_at="chunk")
    return trial_records(chosen, res, envs), res


def sweep_results(method: str, d: int, budget: dict, params: dict, host: dict, trials_key: str, split: str,
                  job_key: str, max_steps: int, wall_s: float, records) -> tuple[str, dict]:
    """-> (results.json text in the hwm-pusht-results schema, the job's one-line summary)."""
    from hwm.pusht.results import PushTSweepResults

    res = PushTSweepResults(method=method, planner="cem", d=d, budget=budget, params=params, host=host,
                            trials_key=trials_key, split=split, job_key=job_key, max_steps=max_steps,
                            eval_wall_s=wall_s, trials=records)
    wins = sum(r.success for r in records)
    return res.to_json(), {
        "method": method, "d": d, "split": split, "budget": budget, "n": len(records), "successes": wins,
        "success_rate": wins / len(records), "successes_any_step": sum(r.success_any_step for r in records),
        "planning_time_s_mean": float(np.mean([r.planning_time_s for r in records])), "eval_wall_s": round(wall_s, 2)}


def load_split_trials(path, d: int, max_trials: int = 0):
    """The trials of one d from a trials file, and the file's split ("validation" / "test")."""
    from hwm.pusht.trials import load_trials, read_split

    chosen = [t for t in load_trials(path) if t.d == d]
    chosen = chosen[:max_trials] if max_trials else chosen
    if not chosen:
        raise ValueError(f"{path}: no trials with d = {d}; add d to the trials stage's distances")
    return chosen, read_split(path)
