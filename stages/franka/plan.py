"""Stage `franka_plan`: closed-loop Franka evaluation with the learned low level (hwm.franka.wm),
one job per (method, task family, CEM budget, trial set): the paper's learned rows.

- `flat`: CEM over `horizon` actions through the learned predictor toward the goal's latent (its
  rendered frame and the arm's goal pose), replanned after each executed chunk of `k` actions:
  the paper's flat VJEPA2-AC planner at CPU scale. On pick-and-place it should park, as the
  simulator's flat row does.
- `subgoals`: the same planner toward the expert's manual subgoals one after another (the trials'
  via_qpos, rendered and encoded as the goal is; at most `subgoal_steps` actions each), then the
  goal: the paper's manual-subgoal control (§5.1) with the learned model.
- `hierarchical`: CEM over `hl_horizon` 4-D macro-actions through the HWM high level
  (hwm.franka.highlevel) toward the goal, replanned every `hl_every` actions for the whole
  budget; its first predicted waypoint is the low level's subgoal (hwm.franka.learned).
  `action_mode: delta` plans the paper's delta-pose high level instead (the summed end-effector
  change), the model of the franka_train_hwm job with the same action_mode.
CEM's actions stay inside the model's data box (FrankaWM.action_box). Success is tested where an
executed chunk ends; the any-step figure is kept, named as lenient. Observations are rendered and
encoded at every replan; proprioception is the arm's forward kinematics (hwm.franka.wm.Proprioception).
outs: `results.json` (hwm-franka-results/1, the simulator rows' schema).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

from stages.api import JobContext

METHODS = ("flat", "subgoals", "hierarchical")
FAMILIES = ("pick_place", "drawer")


@dataclass
class Params:
    method: str = "flat"
    family: str = "pick_place"
    budget: dict[str, int] = field(default_factory=dict)  # overrides of samples / iterations / horizon (matrix axis)
    samples: int = 128
    iterations: int = 5
    horizon: int = 2  # the paper's Franka low level plans 2 steps
    elites: int = 16
    init_std: float = 0.5
    k: int = 1
    max_steps: int = 60
    subgoal_steps: int = field(default=25, metadata={"when": {"method": ("subgoals",)}})
    hl_samples: int = field(default=256, metadata={"when": {"method": ("hierarchical",)}})
    hl_iterations: int = field(default=5, metadata={"when": {"method": ("hierarchical",)}})
    hl_horizon: int = field(default=2, metadata={"when": {"method": ("hierarchical",)}})  # N = 3 waypoints: 2 macro-steps
    hl_elites: int = field(default=16, metadata={"when": {"method": ("hierarchical",)}})
    hl_every: int = field(default=4, metadata={"when": {"method": ("hierarchical",)}})  # actions between high-level replans
    # the high level planned (a matrix axis shared with franka_train_hwm's): "macro" or the "delta"-pose baseline
    action_mode: str = field(default="macro", metadata={"when": {"method": ("hierarchical",)}})
    max_trials: int = 0
    trials: str = "franka_trials"


def run(p: Params, ctx: JobContext) -> dict:
    import numpy as np
    import torch

    from hwm.franka.env import EnvParams, FrankaEnv
    from hwm.franka.highlevel import load_franka_hwm
    from hwm.franka.learned import receding_hierarchy
    from hwm.franka.oracles import FrankaDynamics
    from hwm.franka.planning import family_trials, results_json, run_trials, subgoal_planner
    from hwm.franka.tasks import load_trials
    from hwm.franka.wm import Proprioception, load_franka_wm
    from hwm.planners.hierarchical import FlatPlanner
    from hwm.planners.macro import macro_cem
    from hwm.planners.spec import SamplerSpec, build_sampler
    from stages.evaluation import Evaluation, check_choice, resolve_budget, run_evaluation

    check_choice("method", p.method, METHODS)
    check_choice("family", p.family, FAMILIES)
    b = resolve_budget({"samples": p.samples, "iterations": p.iterations, "horizon": p.horizon}, p.budget)
    torch.set_num_threads(max(1, ctx.threads))
    art = ctx.one(p.trials)
    all_trials, meta = load_trials(art.file("trials.json"))
    chosen = family_trials(all_trials, p.family, p.max_trials)
    split = meta.get("split", "test")
    model, _ = load_franka_wm(ctx.one("franka_train_wm").file("model.npz"))
    prop_of = Proprioception()
    box = model.action_box.tolist()
    spec = SamplerSpec(planner="cem", samples=b["samples"], horizon=b["horizon"], iterations=b["iterations"],
                       std=p.init_std, elites=p.elites)
    low = build_sampler(spec, model.rollout, model.cost, model.cfg.step_action_dim, lower=box[0], upper=box[1])

    @torch.no_grad()
    def encode(obs, qpos, qvel, rows):
        prop, _ = prop_of(np.asarray(qpos)[:, :18])
        return model.encode(torch.from_numpy(np.ascontiguousarray(obs)), torch.from_numpy(prop))

    held = []  # what close() releases
    if p.method == "subgoals":  # the subgoal frames rendered as the goal's is; reached: tested on the true state
        sim, camera = FrankaDynamics(), FrankaEnv(EnvParams(resolution=model.cfg.image_size))
        held += [sim, camera]
        frames = lambda q, v: np.stack([camera.reset_to(qi, vi) for qi, vi in zip(q, v)])  # noqa: E731
        planner = subgoal_planner(low, chosen, lambda q, v: encode(frames(q, v), q, v, None), sim.reached,
                                  p.subgoal_steps, p.max_steps)
    elif p.method == "hierarchical":
        high, _ = load_franka_hwm(ctx.one("franka_train_hwm").file("model.npz"))
        if high.cfg.action_mode != p.action_mode:
            raise ValueError(f"franka_plan asks for the {p.action_mode!r} high level but its franka_train_hwm input is "
                             f"{high.cfg.action_mode!r}; give both stages the same action_mode axis")
        hl = SamplerSpec(planner="cem", samples=p.hl_samples, horizon=p.hl_horizon, iterations=p.hl_iterations,
                         std=0.0, elites=p.hl_elites)
        planner = receding_hierarchy(macro_cem(hl, high, model.cost), low, high.rollout, p.hl_horizon, p.max_steps,
                                     p.hl_every)
    else:
        planner = FlatPlanner(low, max_steps=p.max_steps)

    def write(records, host, wall_s):
        text, summary = results_json(p.method, b, asdict(p), host, split, art.key, ctx.key, p.max_steps, wall_s, records)
        (ctx.out / "results.json").write_text(text)
        return summary

    return run_evaluation(ctx, Evaluation(
        describe=f"learned {p.method} on {p.family}: {len(chosen)} {split} trials, budget {b}",
        run=lambda progress: run_trials(chosen, planner, encode, ctx.seed, p.k, model.cfg.image_size, progress),
        write=write, close=lambda: [h.close() for h in held]))
