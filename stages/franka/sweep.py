"""Stage `franka_sweep`: closed-loop Franka evaluation with the simulator and chance, one job per
(method, task family, CEM budget, trial set).

Every trial of the family (`pick_place` or `drawer`) is planned in one batched computation
(hwm.eval.evaluate) and steps its own FrankaEnv; CEM over `horizon` actions, replanned after
each executed chunk of `k` actions (MPC), for at most `max_steps` actions (0.2 s each).
- `oracle`: the simulator as the world model, the state distance to the goal as the cost
  (hwm.franka.oracles): the paper's flat planner with perfect dynamics. On a non-greedy task it
  must fail (the distance must rise before it falls); where it succeeds the task is greedy.
- `oracle_subgoals`: the same planner toward the expert's manual subgoals one after another (the
  trials' via_qpos, at most `subgoal_steps` actions each), then the goal: the ceiling, and the
  paper's manual-subgoal control (§5.1) with perfect dynamics.
- `random`: chance, the same CEM with a goal-blind cost (its plans are its random samples).
Success is tested where an executed chunk ends; the any-step figure is kept, named as lenient.
outs: `results.json` (hwm-franka-results/1, hwm.franka.planning).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

from stages.api import JobContext

METHODS = ("oracle", "oracle_subgoals", "random")
FAMILIES = ("pick_place", "drawer")


@dataclass
class Params:
    method: str = "oracle"
    family: str = "pick_place"  # the tasks planned: pick_place (10 configurations) or drawer (7)
    budget: dict[str, int] = field(default_factory=dict)  # overrides of samples / iterations / horizon (matrix axis)
    samples: int = 32  # CEM samples per replan
    iterations: int = 3  # CEM refits per replan
    horizon: int = 2  # planned actions (the paper's low level: 2; its flat planner: 6)
    elites: int = 8
    init_std: float = 0.5  # CEM's initial std per action dimension (actions in [-1, 1]; 0.3 crept toward a drawer handle at 1.5 cm a step)
    k: int = 1  # actions executed per replan (the paper's k = 1; with k = 2 CEM's jitter missed a drawer handle)
    max_steps: int = 60  # actions per trial (12 s; the experts need 6-45)
    subgoal_steps: int = 25  # oracle_subgoals: actions a manual subgoal may take before the next one
    max_trials: int = 0  # evaluate only the first N trials of each configuration (0 = all)
    trials: str = "franka_trials"  # the upstream stage whose trials.json is planned (its split goes into the results)


def run(p: Params, ctx: JobContext) -> dict:
    import torch

    from hwm.franka.oracles import FrankaDynamics, state_cost
    from hwm.franka.planning import action_cem, family_trials, results_json, run_trials, subgoal_planner
    from hwm.franka.tasks import load_trials
    from hwm.planners.costs import RandomCost
    from hwm.planners.hierarchical import FlatPlanner
    from hwm.planners.spec import SamplerSpec
    from stages.evaluation import Evaluation, check_choice, resolve_budget, run_evaluation

    check_choice("method", p.method, METHODS)  # 1
    check_choice("family", p.family, FAMILIES)
    b = resolve_budget({"samples": p.samples, "iterations": p.iterations, "horizon": p.horizon}, p.budget)  # 2
    torch.set_num_threads(max(1, ctx.threads))
    art = ctx.one(p.trials)  # 3
    all_trials, meta = load_trials(art.file("trials.json"))
    chosen = family_trials(all_trials, p.family, p.max_trials)
    split = meta.get("split", "test")

    sim = FrankaDynamics()  # 4
    chance = p.method == "random"
    rollout = (lambda z0, a: z0[:, None].expand(-1, a.shape[1], -1)) if chance else sim.rollout  # chance consults no model
    spec = SamplerSpec(planner="cem", samples=b["samples"], horizon=b["horizon"], iterations=b["iterations"],
                       std=p.init_std, elites=p.elites)
    low = action_cem(spec, rollout, RandomCost(ctx.seed) if chance else state_cost)
    if p.method == "oracle_subgoals":
        planner = subgoal_planner(low, chosen, sim.state, sim.reached, p.subgoal_steps, p.max_steps)
    else:
        planner = FlatPlanner(low, max_steps=p.max_steps)
    encode = lambda obs, qpos, qvel, rows: sim.state(qpos, qvel)  # noqa: E731

    def write(records, host, wall_s):
        text, summary = results_json(p.method, b, asdict(p), host, split, art.key, ctx.key, p.max_steps, wall_s, records)
        (ctx.out / "results.json").write_text(text)
        return summary

    return run_evaluation(ctx, Evaluation(  # 5
        describe=f"{p.method} on {p.family}: {len(chosen)} {split} trials, budget {b}",
        run=lambda progress: run_trials(chosen, planner, encode, ctx.seed, p.k, None, progress),
        write=write, close=sim.close))
