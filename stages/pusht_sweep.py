"""Stage `pusht_sweep`: closed-loop Push-T evaluation of one method at one budget on one d.

One job per matrix point (method × d × budget); every trial of that d is planned in one batched
computation (hwm.eval.evaluate) and steps its own PushTEnv. The planner is CEM (the paper's and
DINO-WM's Push-T planner) over `horizon` planned steps of `frameskip` env actions, replanned
after each planned step (MPC), for at most `budget_mult` × d env steps.
- `oracle`: the simulator as the world model (hwm.planners.pusht_oracles), DINO-WM's success
  terms on the final predicted state as the cost: the ceiling any learned model plans under.
- `random`: chance, the same CEM with a goal-blind cost (its plans are its random samples; no
  world model is consulted).
deps: `pusht_trials` (trials.json). outs: `results.json` (hwm.analysis.pusht_results).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

from stages.api import JobContext

METHODS = ("oracle", "random")


@dataclass
class Params:
    method: str = "oracle"
    d: int = 50  # evaluate the trials drawn this many env steps apart
    budget: dict[str, int] = field(default_factory=dict)  # overrides of samples / iterations / horizon (matrix axis)
    samples: int = 300  # CEM samples per replan (DINO-WM: 300)
    iterations: int = 30  # CEM refits per replan (DINO-WM: 30)
    horizon: int = 5  # planned steps (DINO-WM: 5)
    elites: int = 30  # DINO-WM: topk 30
    init_std: float = 0.3  # CEM's initial std per action dimension (actions in [-1, 1], 25 units per 0.25)
    frameskip: int = 5  # env actions per planned step (DINO-WM: 5)
    cost: str = field(default="all", metadata={"when": {"method": ("oracle",)}})  # oracle: "all" predicted steps (the sooner the cheaper) or the "final" one (DINO-WM)
    budget_mult: float = 2.0  # env-step budget of a trial = budget_mult × d
    max_trials: int = 0  # evaluate only the first N trials of this d (0 = all)


def run(p: Params, ctx: JobContext) -> dict:
    import time

    import numpy as np
    import torch

    from hwm.analysis.pusht_results import PushTSweepResults, PushTTrialRecord
    from hwm.envs.pusht import PushTEnv
    from hwm.envs.pusht_trials import load_trials
    from hwm.eval import EvalTrial, evaluate
    from hwm.planners.cem import CEM, CEMConfig
    from hwm.planners.frameskip import Frameskip, clipped_actions
    from hwm.planners.hierarchical import FlatPlanner
    from hwm.planners.oracles import RandomCost
    from hwm.planners.pusht_oracles import PushTDynamics, final_state_cost, state_cost
    from stages.host import host_description

    if p.method not in METHODS:
        raise ValueError(f"method must be one of {list(METHODS)}, got {p.method!r}")
    b = {"samples": p.samples, "iterations": p.iterations, "horizon": p.horizon}
    unknown = set(p.budget) - set(b)
    if unknown:
        raise ValueError(f"unknown budget keys {sorted(unknown)}; use {sorted(b)}")
    b.update({k: int(v) for k, v in p.budget.items()})
    torch.set_num_threads(max(1, ctx.threads))
    trials_art = ctx.one("pusht_trials")
    chosen = [t for t in load_trials(trials_art.file("trials.json")) if t.d == p.d]
    chosen = chosen[: p.max_trials] if p.max_trials else chosen
    if not chosen:
        raise ValueError(f"trials.json has no trials with d = {p.d}; add d to pusht_trials' distances")

    sim = PushTDynamics(p.frameskip)
    A = 2 * p.frameskip
    if p.cost not in ("all", "final"):
        raise ValueError(f"cost must be 'all' or 'final', got {p.cost!r}")
    cost = {"all": state_cost, "final": final_state_cost}[p.cost] if p.method == "oracle" else RandomCost(ctx.seed)
    # chance needs no model: its cost ignores the predictions, so a constant rollout stands in
    rollout = sim.rollout if p.method == "oracle" else lambda z0, a: z0[:, None].expand(-1, a.shape[1], -1)
    cem = CEM(rollout, cost, CEMConfig(samples=b["samples"], horizon=b["horizon"], action_dim=A,
                                           elites=min(p.elites, b["samples"]), iterations=b["iterations"],
                                           init_std=p.init_std, lower=[-1.0] * A, upper=[1.0] * A))
    max_steps = int(round(p.budget_mult * p.d))
    planner = Frameskip(FlatPlanner(cem, max_steps=max_steps), p.frameskip)
    seeds = np.random.SeedSequence(ctx.seed % (2**63)).generate_state(len(chosen), dtype=np.uint64) % (2**62)
    eval_trials = [EvalTrial(np.array(t.start_qpos), np.array(t.start_qvel), np.array(t.goal_qpos), seed=int(s))
                   for t, s in zip(chosen, seeds)]
    ctx.log.info("%s at d = %d: %d trials, budget %s", p.method, p.d, len(chosen), b)
    t0 = time.perf_counter()
    envs = []  # kept to read each trial's final state (PushTEnv.close releases nothing)

    def make_env(trial):
        envs.append(PushTEnv(render=False))
        return envs[-1]

    # the goal's zero velocity comes shaped like its qpos (hwm.eval): the state takes the first two
    encode = lambda obs, qpos, qvel, rows: sim.state(qpos, qvel[:, :2])  # noqa: E731
    res = evaluate(eval_trials, make_env, encode, clipped_actions, planner,
                   k=p.frameskip, render=False, progress=lambda f, m="": ctx.progress(f, m))
    wall_s = time.perf_counter() - t0
    records = []
    for i, (t, r) in enumerate(zip(chosen, res.records)):
        path = res.xy[i, : r["steps"] + 1]
        final = tuple(float(v) for v in envs[i].qpos)
        records.append(PushTTrialRecord(
            trial=t.id, d=t.d, start_qpos=tuple(t.start_qpos), goal_qpos=tuple(t.goal_qpos), final_qpos=final,
            success=r["success"], steps_to_success=r["steps_to_success"], steps=r["steps"],
            final_distance=r["final_distance"], planning_time_s=r["planning_time_s"], seed=r["seed"],
            block_xy=[tuple(round(float(v), 2) for v in xy) for xy in path]))
    host = {**host_description(), "threads": torch.get_num_threads(), "device": "cpu"}
    results = PushTSweepResults(method=p.method, planner="cem", d=p.d, budget=b, params=asdict(p), host=host,
                                trials_key=trials_art.key, job_key=ctx.key, max_steps=max_steps,
                                eval_wall_s=wall_s, trials=records)
    (ctx.out / "results.json").write_text(results.to_json())
    successes = sum(r.success for r in records)
    return {"method": p.method, "d": p.d, "budget": b, "n": len(records), "successes": successes,
            "success_rate": successes / len(records),
            "planning_time_s_mean": float(np.mean([r.planning_time_s for r in records])), "eval_wall_s": round(wall_s, 2)}

