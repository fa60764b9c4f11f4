"""Stage `pusht_sweep`: closed-loop Push-T evaluation of one method at one budget on one d.

One job per matrix point (method × d × budget); every trial of that d is planned in one batched
computation (hwm.eval.evaluate) and steps its own PushTEnv. The planner is CEM (the paper's and
DINO-WM's Push-T planner) over `horizon` planned steps of `frameskip` env actions, replanned
after each planned step (MPC), for at most `budget_mult` × d env steps.
- `oracle`: the simulator as the world model (hwm.pusht.oracles), DINO-WM's success
  terms on the final predicted state as the cost: the ceiling any learned model plans under.
- `oracle_subgoals`: the `oracle` CEM toward the demonstration's own states every `via_every`
  steps (the trials' via_qpos), then the goal (hwm.pusht.planning.demo_subgoal_planner): what a
  perfect high level adds with perfect dynamics.
- `oracle_agent_only`: the simulator with the agent's goal position alone in the cost (no block):
  how far walking the agent to its goal gets, with perfect dynamics (the learned agent-only
  baseline's ceiling).
- `random`: chance, the same CEM with a goal-blind cost (its plans are its random samples; no
  world model is consulted).
Success is tested where an executed chunk of `frameskip` env steps ends, as DINO-WM's MPC tests it
(hwm.pusht.planning.run_trials); the any-step figure is kept beside it, named as lenient.
deps: the trials stage named by `trials` (trials.json; its split, validation or test, goes into
the results). outs: `results.json` (hwm.pusht.results).
"""
from __future__ import annotations

from dataclasses import dataclass, field

from stages.api import JobContext

METHODS = ("oracle", "oracle_subgoals", "oracle_agent_only", "random")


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
    trials: str = "pusht_trials"  # the upstream stage whose trials.json is planned (its split goes into the results)


def run(p: Params, ctx: JobContext) -> dict:
    import numpy as np
    import torch

    from hwm.planners.frameskip import Frameskip
    from hwm.planners.hierarchical import FlatPlanner
    from hwm.planners.costs import RandomCost
    from hwm.planners.spec import SamplerSpec
    from hwm.pusht.oracles import PushTDynamics, agent_cost, final_state_cost, state_cost
    from hwm.pusht.planning import demo_subgoal_planner, load_split_trials, low_level_cem
    from stages.evaluation import check_choice, resolve_budget
    from stages.pusht.evaluation import evaluate_pusht

    check_choice("method", p.method, METHODS)
    check_choice("cost", p.cost, ("all", "final"))
    b = resolve_budget({"samples": p.samples, "iterations": p.iterations, "horizon": p.horizon}, p.budget)
    torch.set_num_threads(max(1, ctx.threads))
    trials_art = ctx.one(p.trials)
    chosen, split = load_split_trials(trials_art.file("trials.json"), p.d, p.max_trials)

    sim = PushTDynamics(p.frameskip)
    chance = p.method == "random"
    costs = {"all": state_cost, "final": final_state_cost}
    cost = RandomCost(ctx.seed) if chance else agent_cost if p.method == "oracle_agent_only" else costs[p.cost]
    # chance needs no model: its cost ignores the predictions, so a constant rollout stands in
    rollout = (lambda z0, a: z0[:, None].expand(-1, a.shape[1], -1)) if chance else sim.rollout
    spec = SamplerSpec(planner="cem", samples=b["samples"], horizon=b["horizon"], iterations=b["iterations"],
                       std=p.init_std, elites=p.elites)
    cem = low_level_cem(spec, rollout, cost, 2 * p.frameskip)
    max_steps = int(round(p.budget_mult * p.d))
    if p.method == "oracle_subgoals":
        planner = demo_subgoal_planner(cem, chosen, lambda q: sim.state(q, np.zeros((len(q), 2))),
                                       p.budget_mult, p.frameskip, max_steps)
    else:
        planner = Frameskip(FlatPlanner(cem, max_steps=max_steps), p.frameskip)
    # the goal's zero velocity comes shaped like its qpos (hwm.eval): the state takes the first two
    encode = lambda obs, qpos, qvel, rows: sim.state(qpos, qvel[:, :2])  # noqa: E731
    return evaluate_pusht(p, ctx, chosen, planner, encode, None, b, trials_art.key, split, max_steps)
