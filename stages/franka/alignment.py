"""Stage `franka_alignment`: the paper's action-alignment table on the Franka (hwm.franka.alignment):
from each pick-and-place test trial's start, the first plan of the learned flat planner, of the
hierarchical planner over learned macro-actions and over the delta-pose baseline, and of the low
level toward the true grasp subgoal (the reference), each summed over its primitive actions and
compared with the expert's delta pose to the grasp point (cosine, ℓ1), `seeds` plan seeds per trial.

deps: `franka_trials`, `franka_train_wm`, `franka_train_hwm` (both action modes).
outs: `alignment.json` (hwm-franka-alignment/1: per row mean ± SE and every plan).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

from stages.api import JobContext


@dataclass
class Params:
    samples: int = 128  # the learned rows' low-level CEM (franka_plan's)
    iterations: int = 5
    horizon: int = 2
    elites: int = 16
    init_std: float = 0.5
    hl_samples: int = 256
    hl_iterations: int = 5
    hl_horizon: int = 2
    hl_elites: int = 16
    seeds: int = 3  # plan seeds per trial


def run(p: Params, ctx: JobContext) -> dict:
    import numpy as np
    import torch

    from hwm.eval import trial_seeds
    from hwm.franka.alignment import alignment, alignment_json, first_plan_displacement, summarise
    from hwm.franka.env import EnvParams, FrankaEnv
    from hwm.franka.highlevel import load_franka_hwm
    from hwm.franka.learned import receding_hierarchy
    from hwm.franka.tasks import load_trials
    from hwm.franka.wm import Proprioception, load_franka_wm
    from hwm.planners.hierarchical import FlatPlanner
    from hwm.planners.macro import macro_cem
    from hwm.planners.spec import SamplerSpec, build_sampler

    torch.set_num_threads(max(1, ctx.threads))
    art = ctx.one("franka_trials")
    chosen = [t for t in load_trials(art.file("trials.json"))[0] if t.kind == "pick_place"]
    if not chosen:
        raise ValueError("franka_alignment: the trials file holds no pick-and-place trials; add them to franka_trials")
    model, _ = load_franka_wm(ctx.one("franka_train_wm").file("model.npz"))
    highs = {h.cfg.action_mode: h for h in (load_franka_hwm(a.file("model.npz"))[0] for a in ctx.inputs["franka_train_hwm"])}
    box = model.action_box.tolist()
    low = build_sampler(SamplerSpec(planner="cem", samples=p.samples, horizon=p.horizon, iterations=p.iterations,
                                    std=p.init_std, elites=p.elites), model.rollout, model.cost, 4, lower=box[0], upper=box[1])
    hl = SamplerSpec(planner="cem", samples=p.hl_samples, horizon=p.hl_horizon, iterations=p.hl_iterations, std=0.0,
                     elites=p.hl_elites)
    planners = {"flat": FlatPlanner(low, 60)}
    for mode, high in highs.items():
        planners["hierarchical" if mode == "macro" else f"hierarchical_{mode}"] = receding_hierarchy(
            macro_cem(hl, high, model.cost), low, high.rollout, p.hl_horizon, 60, 1)
    env, prop = FrankaEnv(EnvParams(resolution=model.cfg.image_size)), Proprioception()

    @torch.no_grad()
    def encode(q, v):
        obs = env.reset_to(np.asarray(q), np.asarray(v))
        return model.encode(torch.from_numpy(obs[None]), torch.from_numpy(prop(np.asarray(q)[None])[0])), env.ee

    rows: dict[str, list[dict]] = {name: [] for name in [*planners, "subgoal_reference"]}
    for i, t in enumerate(chosen):
        ctx.progress(i / len(chosen), t.task)
        (z, ee0), (z_goal, _) = encode(t.start_qpos, t.start_qvel), encode(t.goal_qpos, t.goal_qvel)
        z_sub, ee_sub = encode(t.via_qpos[0], t.via_qvel[0])  # the grasp point: the first manual subgoal
        expert = ee_sub - ee0
        targets = {**{name: (pl, z_goal) for name, pl in planners.items()}, "subgoal_reference": (planners["flat"], z_sub)}
        for s in trial_seeds(ctx.seed + i, p.seeds):
            for name, (pl, goal) in targets.items():
                cos, l1 = alignment(first_plan_displacement(pl, z, goal, s, env.p.max_step_m), expert)
                rows[name].append({"task": t.task, "trial_seed": t.seed, "plan_seed": int(s), "cos": cos, "l1": l1})
    env.close()
    (ctx.out / "alignment.json").write_text(alignment_json(rows, asdict(p), art.key))
    return {name: {k: round(v, 3) for k, v in s.items()} for name, s in summarise(rows).items()}
