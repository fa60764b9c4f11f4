"""Stage `pusht_sweep`: closed-loop Push-T evaluation of one method at one budget on one d.

One job per matrix point (method × d × budget); every trial of that d is planned in one batched
computation (hwm.eval.evaluate) and steps its own PushTEnv. The planner is CEM (the paper's and
DINO-WM's Push-T planner) over `horizon` planned steps of `frameskip` env actions, replanned
after each planned step (MPC), for at most `budget_mult` × d env steps.
- `oracle`: the simulator as the world model (hwm.planners.pusht_oracles), DINO-WM's success
  terms on the final predicted state as the cost: the ceiling any learned model plans under.
- `oracle_subgoals`: the `oracle` CEM toward the demonstration's own states every `via_every`
  steps (the trials' via_qpos), then the goal (hwm.pusht_planning.demo_subgoal_planner): what a
  perfect high level adds with perfect dynamics.
- `random`: chance, the same CEM with a goal-blind cost (its plans are its random samples; no
  world model is consulted).
deps: `pusht_trials` (trials.json). outs: `results.json` (hwm.analysis.pusht_results).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

from stages.api import JobContext

METHODS = ("oracle", "oracle_subgoals", "random")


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
    cost: str = field(default="all", metadata={"when": {"method": ("oracle", "oracle_subgoals")}})  # oracle: "all" predicted steps (the sooner the cheaper) or the "final" one (DINO-WM)
    budget_mult: float = 2.0  # env-step budget of a trial = budget_mult × d
    max_trials: int = 0  # evaluate only the first N trials of this d (0 = all)


def run(p: Params, ctx: JobContext) -> dict:
    import time

    import numpy as np
    import torch

    from hwm.analysis.pusht_results import PushTSweepResults
    from hwm.envs.pusht import PushTEnv
    from hwm.envs.pusht_trials import load_trials
    from hwm.eval import EvalTrial, evaluate
    from hwm.planners.frameskip import Frameskip, clipped_actions
    from hwm.planners.hierarchical import FlatPlanner
    from hwm.planners.oracles import RandomCost
    from hwm.planners.pusht_oracles import PushTDynamics, final_state_cost, state_cost
    from hwm.pusht_planning import demo_subgoal_planner, low_level_cem, trial_records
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
    chance = p.method == "random"
    cost = RandomCost(ctx.seed) if chance else {"all": state_cost, "final": final_state_cost}[p.cost]
    # chance needs no model: its cost ignores the predictions, so a constant rollout stands in
    rollout = (lambda z0, a: z0[:, None].expand(-1, a.shape[1], -1)) if chance else sim.rollout
    cem = low_level_cem(rollout, cost, A, {**b, "elites": p.elites, "init_std": p.init_std})
    max_steps = int(round(p.budget_mult * p.d))
    if p.method == "oracle_subgoals":
        planner = demo_subgoal_planner(cem, chosen, lambda q: sim.state(q, np.zeros((len(q), 2))),
                                       p.budget_mult, p.frameskip, max_steps)
    else:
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
    records = trial_records(chosen, res, envs)
    host = {**host_description(), "threads": torch.get_num_threads(), "device": "cpu"}
    results = PushTSweepResults(method=p.method, planner="cem", d=p.d, budget=b, params=asdict(p), host=host,
                                trials_key=trials_art.key, job_key=ctx.key, max_steps=max_steps,
                                eval_wall_s=wall_s, trials=records)
    (ctx.out / "results.json").write_text(results.to_json())
    successes = sum(r.success for r in records)
    return {"method": p.method, "d": p.d, "budget": b, "n": len(records), "successes": successes,
            "success_rate": successes / len(records),
            "planning_time_s_mean": float(np.mean([r.planning_time_s for r in records])), "eval_wall_s": round(wall_s, 2)}

