"""`toy_sweep`: one method at one budget, the evaluation template's five steps (stages/evaluation.py)."""
from __future__ import annotations

import json
from dataclasses import dataclass, field

from stages.api import JobContext
from stages.evaluation import Evaluation, check_choice, resolve_budget, run_evaluation

METHODS = ("oracle", "random")


@dataclass
class Params:
    method: str = "oracle"
    budget: dict[str, int] = field(default_factory=dict)  # overrides of samples / horizon (matrix axis)
    samples: int = 32
    horizon: int = 4
    max_steps: int = 30
    trials: str = "toy_trials"  # the trials stage planned: toy_trials (test) or toy_trials_val


def run(p: Params, ctx: JobContext) -> dict:
    import numpy as np
    import torch

    from hwm.eval import EvalTrial, evaluate, trial_seeds
    from hwm.planners.costs import RandomCost, StepMSECost
    from hwm.planners.hierarchical import FlatPlanner
    from hwm.planners.spec import SamplerSpec, build_sampler
    from tests.toy_family.env import PointEnv, rollout

    check_choice("method", p.method, METHODS)  # 1
    b = resolve_budget({"samples": p.samples, "horizon": p.horizon}, p.budget)  # 2
    art = ctx.one(p.trials)  # 3
    data = json.loads(art.file("trials.json").read_text())
    chosen = [EvalTrial(np.array(t["start"]), np.zeros(2), np.array(t["goal"]), seed=s)
              for t, s in zip(data["trials"], trial_seeds(ctx.seed, len(data["trials"])))]
    cost = RandomCost(ctx.seed) if p.method == "random" else StepMSECost(None)  # 4
    spec = SamplerSpec(planner="cem", samples=b["samples"], horizon=b["horizon"], iterations=3, std=0.5, elites=4)
    planner = FlatPlanner(build_sampler(spec, rollout, cost, 2, lower=[-1, -1], upper=[1, 1]), max_steps=p.max_steps)
    encode = lambda obs, qpos, qvel, rows: torch.as_tensor(qpos[:, :2], dtype=torch.float32)  # noqa: E731 - the state

    def write(res, host, wall_s):
        out = {"method": p.method, "budget": b, "split": data["split"], "host": host, "wall_s": wall_s,
               "success": [r["success"] for r in res.records],
               "planning_time_s": float(np.mean([r["planning_time_s"] for r in res.records]))}
        (ctx.out / "results.json").write_text(json.dumps(out))
        return {"successes": sum(out["success"]), "n": len(chosen)}

    return run_evaluation(ctx, Evaluation(  # 5
        describe=f"{p.method}: {len(chosen)} {data['split']} trials, budget {b}",
        run=lambda progress: evaluate(chosen, lambda tr: PointEnv(), encode, lambda a: a.numpy(), planner, k=2,
                                      render=False, progress=progress),
        write=write))
