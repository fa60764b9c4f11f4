"""Stage `sweep`: closed-loop evaluation of one planner at one budget on one distance band.

One job per matrix point (method x band x budget). All trials of the band are planned in one
batched computation (hwm.eval.evaluate); each trial steps its own MuJoCo env.
deps: `train_pldm` (model.npz), `train_hwm` (model.npz; hierarchical only), the trials stage named
by `trials` (trials.json: `trials`, the test trials, or `trials_val`, where the report chooses a
method's budget; its split goes into the results), `stats` (stats.json: normalisation and the render spec of the training frames).
outs: `results.json` (per-trial records, budget, host CPU, thread count, device) and
`trajectories.npz` (executed xy, decoded subgoals and high-level plans, world coordinates).

Budget: the fields `samples`, `horizon`, `hl_samples`, `hl_horizon_max`, `low_horizon` can be
set directly or through `budget` (a dict, the sweep's matrix axis, overriding them). `samples`
is the low-level sample count of either method (flat: the flat planner's).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

from stages.api import JobContext

FLAT_BUDGET_KEYS = ("samples", "horizon")
METHODS = ("flat", "hierarchical", "random", "oracle", "bfs")
HIERARCHICAL_BUDGET_KEYS = ("samples", "hl_samples", "hl_horizon_max")


# Which methods read a param: the others leave it out of their job key (workers.pipeline.used_params),
# so changing a hierarchical-only param does not re-run the flat, chance or ceiling points.
FLAT_LIKE = ("flat", "random", "oracle")
HIER = ("hierarchical",)


def when(*methods: str, planner: tuple[str, ...] = ()) -> dict:
    cond = {"method": methods} if methods else {}
    return {"when": {**cond, **({"planner": planner} if planner else {})}}


@dataclass
class Params:
    # "flat", "hierarchical", or a reference row of the ladder (hwm.maze.oracles): "random" (chance:
    # MPPI with a goal-blind cost), "oracle" (flat MPPI, the simulator as world model, Euclidean cost),
    # "bfs" (the learned low level toward BFS-path subgoals `bfs_spacing` cells ahead: manual subgoals)
    method: str = "flat"
    band: list[int] = field(default_factory=lambda: [9, 12])  # evaluate the trials drawn for this BFS band
    budget: dict[str, int] = field(default_factory=dict)  # overrides of the budget fields (matrix axis)
    max_trials: int = 0  # evaluate only the first N trials of the band (0 = all)
    trials: str = "trials"  # the upstream trials stage: `trials` (test) or `trials_val` (budgets are chosen on it)
    samples: int = 250  # low-level MPPI samples (flat planner, or the hierarchical low level)
    horizon: int = field(default=200, metadata=when(*FLAT_LIKE))  # flat MPPI horizon (paper: 150 / 200 / 250 by band)
    flat_steps: int = field(default=500, metadata=when(*FLAT_LIKE, "bfs"))  # env-step budget of flat planning
    flat_cost: str = field(default="mse", metadata=when("flat", "oracle"))  # "mse" (code) or "l1_final" (paper text)
    flat_cost_last: int = field(default=3, metadata=when("flat", "oracle"))  # "mse" sums the last m steps (0 = all)
    planner: str = "mppi"  # sampling planner of both levels: "mppi" (the maze code) or "cem" (Push-T / Franka)
    noise_var: float = 5.0  # low-level sampling covariance diagonal (normalised action units)
    lam: float = field(default=0.0025, metadata=when(planner=("mppi",)))  # MPPI temperature lambda (both levels)
    iterations: int = field(default=1, metadata=when(planner=("mppi",)))  # MPPI iterations per replan (both levels)
    k: int = 4  # replan every k env steps
    cem_elites: int = field(default=10, metadata=when(planner=("cem",)))  # CEM: elites refitted to (per level)
    cem_iterations: int = field(default=3, metadata=when(planner=("cem",)))  # CEM: refits per replan
    cem_var_ema: float = field(default=0.0, metadata=when(planner=("cem",)))  # CEM: weight of the previous std
    hl_samples: int = field(default=2000, metadata=when(*HIER))  # high-level MPPI samples
    hl_horizon_max: int = field(default=35, metadata=when(*HIER))  # H_max; budget = stride * H_max + final_flat_steps
    hl_horizon_min: int = field(default=3, metadata=when(*HIER))  # floor of the shrinking high-level horizon
    hl_noise_var: float = field(default=10.0, metadata=when(*HIER))  # high-level sampling covariance diagonal
    # macro-action clamp = training 2nd-98th percentiles moved this far inside
    hl_bound_margin: float = field(default=0.1, metadata=when(*HIER))
    hl_cost: str = field(default="mse", metadata=when(*HIER))  # high-level cost: "mse" (all steps) or "l1_final"
    low_horizon: int = field(default=10, metadata=when(*HIER, "bfs"))  # subgoal-reaching horizon (code 10, paper 15)
    low_cost: str = field(default="mse", metadata=when(*HIER, "bfs"))  # subgoal cost: "mse" (all steps) or "l1_final"
    # flat steps toward the true goal after the hierarchical phase (0: paper text)
    final_flat_steps: int = field(default=15, metadata=when(*HIER))
    stride: int = field(default=0, metadata=when(*HIER))  # env steps per high-level step (0 = the model's chunk_len)
    hl_every: int = field(default=0, metadata=when(*HIER))  # replan the high level every N env steps (0: every replan)
    # MPPI keeps its warm start as sample 0 at level "high", "low", "both" ("": neither)
    keep_nominal: str = field(default="", metadata=when(planner=("mppi",)))
    # map sampled macro-actions onto the macro-action encoder's LayerNorm sphere
    hl_project: bool = field(default=False, metadata=when(*HIER))
    # the upstream stages holding the models: the analyses plan models of their own training stages
    # (pipeline.yaml: analysis_train_pldm / analysis_train_hwm)
    lowlevel: str = "train_pldm"
    highlevel: str = field(default="train_hwm", metadata=when(*HIER))
    # what the planned models are: the analyses' matrix axes, shared with their training stages, pair each
    # job with its models (workers.pipeline.matches); checked against the loaded models
    pred_hidden: int = 0  # the low level's predictor width (0: not checked)
    macro_dim: int = field(default=8, metadata=when(*HIER))  # the high level's macro-action dimension
    action_mode: str = field(default="macro", metadata=when(*HIER))  # its macro-actions: "macro" or "concat"
    bfs_spacing: int = field(default=2, metadata=when("bfs"))  # bfs: subgoal this many cells ahead on the shortest path
    prober_frames: int = field(default=400, metadata=when(*HIER))  # frames for the subgoal prober (0 = no decoding)
    max_floats: int = 2**26  # memory bound of one planning rollout chunk, in floats
    max_rows: int = 256  # samples per planning rollout chunk (CPU convs run fastest at 64-256)
    channels_last: bool = True  # NHWC conv layout for planning (~1.4x on CPU)
    # the device is the job's (ctx.device) and the profile is the report's: neither changes a result


def resolved_budget(p: Params) -> tuple[dict, dict]:
    """(every budget field after `budget` overrides, the budget stored with the results: the
    method's own keys plus every key given in `budget`)."""
    from stages.evaluation import resolve_budget

    all_keys = FLAT_BUDGET_KEYS + HIERARCHICAL_BUDGET_KEYS + ("low_horizon",)
    values = resolve_budget({k: getattr(p, k) for k in all_keys}, p.budget)
    keys = {"hierarchical": HIERARCHICAL_BUDGET_KEYS, "bfs": ("samples", "low_horizon")}.get(p.method, FLAT_BUDGET_KEYS)
    return values, {**{k: values[k] for k in keys}, **{k: int(v) for k, v in p.budget.items()}}


def planner_spec(p: Params, b: dict):
    """The sweep's params and resolved budget `b` as the planner spec hwm builds from
    (hwm.maze.build.MazePlannerSpec): the one place that reads them for the planner."""
    from hwm.maze.build import MazePlannerSpec
    from hwm.planners.spec import SamplerSpec

    def level(samples: int, horizon: int, noise_var: float, name: str) -> SamplerSpec:
        return SamplerSpec(planner=p.planner, samples=samples, horizon=horizon,
                           iterations=p.cem_iterations if p.planner == "cem" else p.iterations, std=noise_var ** 0.5,
                           elites=p.cem_elites, var_ema=p.cem_var_ema, lam=p.lam,
                           keep_nominal=p.keep_nominal in (name, "both"), max_floats=p.max_floats, max_rows=p.max_rows)

    subgoals = p.method in ("hierarchical", "bfs")  # the low level plans toward subgoals
    return MazePlannerSpec(
        method=p.method, low=level(b["samples"], b["low_horizon"] if subgoals else b["horizon"], p.noise_var, "low"),
        high=level(b["hl_samples"], b["hl_horizon_max"], p.hl_noise_var, "high") if p.method == "hierarchical" else None,
        flat_steps=p.flat_steps, flat_cost=p.flat_cost, flat_cost_last=p.flat_cost_last, low_cost=p.low_cost,
        hl_cost=p.hl_cost, hl_bound_margin=p.hl_bound_margin, hl_project=p.hl_project, stride=p.stride,
        hl_horizon_min=p.hl_horizon_min, final_flat_steps=p.final_flat_steps, hl_every=p.hl_every,
        bfs_spacing=p.bfs_spacing, prober_frames=p.prober_frames, channels_last=p.channels_last)


def run(p: Params, ctx: JobContext) -> dict:
    import numpy as np
    import torch

    from hwm.maze.env import MazeEnv, RenderSpec, cell_to_world
    from hwm.maze.trials import load_trials
    from hwm.eval import EvalTrial, evaluate, trial_seeds
    from hwm.maze.closed_loop import pldm_action_fn
    from hwm.maze.pldm import load_pldm
    from hwm.maze.build import build_planner
    from hwm.training import resolve_device
    from stages.evaluation import Evaluation, check_choice, run_evaluation

    check_choice("method", p.method, METHODS)
    check_choice("planner", p.planner, ("mppi", "cem"))
    torch.set_num_threads(max(1, ctx.threads))
    device = resolve_device(ctx.device)
    b, budget = resolved_budget(p)
    trials_art = ctx.one(p.trials)
    trials = load_trials(trials_art.file("trials.json"))
    band = (int(p.band[0]), int(p.band[1]))
    chosen = trials.by_band(band)[: p.max_trials or None]
    if not chosen:
        raise ValueError(f"trials.json has no trials for band {list(band)}; give the trials file trials of "
                         f"that band or drop the band from the sweep's matrix")
    split = str(trials.meta.get("split", "unknown"))
    # starts and goals are rendered as the training data was (its render spec, recorded in stats.json)
    render = RenderSpec.from_dict(json.loads(ctx.one("stats").file("stats.json").read_text()).get("render"), "stats.json")
    low_model, _ = load_pldm(ctx.one(p.lowlevel).file("model.npz"), map_location=device)
    if render.resolution != low_model.cfg.image_size:
        raise ValueError(f"the model expects {low_model.cfg.image_size}px frames, the data was rendered at "
                         f"{render.resolution}px")
    hl_model = None
    if p.method == "hierarchical":
        from hwm.maze.highlevel import load_hwm

        hl_model, _ = load_hwm(ctx.one(p.highlevel).file("model.npz"), map_location=device)
    check_models(p, low_model, hl_model)
    setup = build_planner(planner_spec(p, b), low_model, hl_model, [trials.layouts[t.layout] for t in chosen],
                          [tuple(int(v) for v in t.goal) for t in chosen],
                          {t.layout: trials.layouts[t.layout] for t in chosen}, render, ctx.seed, device)
    eval_trials = [EvalTrial(start_qpos=cell_to_world(np.array(t.start)), start_qvel=np.zeros(2),
                             goal=cell_to_world(np.array(t.goal)), seed=s, env_key=trials.layouts[t.layout])
                   for t, s in zip(chosen, trial_seeds(ctx.seed, len(chosen)))]
    make_env = lambda tr: MazeEnv(tr.env_key, render=render)  # noqa: E731
    return run_evaluation(ctx, Evaluation(
        describe=f"{p.method} on band {list(band)}: {len(chosen)} {split} trials, budget {budget}, device {device}, "
                 f"{torch.get_num_threads()} threads",
        run=lambda progress: evaluate(eval_trials, make_env, setup.encode_fn, pldm_action_fn(low_model), setup.planner,
                                      k=p.k, prober=setup.prober, render=setup.render, device=device, progress=progress),
        write=lambda res, host, wall_s: write_results(p, ctx, band, budget, chosen, eval_trials, res,
                                                      setup.planner.max_steps, wall_s, host, trials_art.key, split),
        close=setup.close), device)


def check_models(p: Params, low_model, hl_model) -> None:
    """The models a job loaded are the ones its params name (a pipeline that pairs a job with another
    stage's models fails here, not in a table)."""
    hidden = getattr(low_model.cfg, "hidden", None)
    if p.pred_hidden and hidden != p.pred_hidden:
        raise ValueError(f"sweep pred_hidden = {p.pred_hidden}, but the low level of {p.lowlevel!r} has predictor width "
                         f"{hidden}: name the same pred_hidden in both stages' matrix")
    if hl_model is not None:
        for name in ("macro_dim", "action_mode"):
            want, got = getattr(p, name), getattr(hl_model.cfg, name)
            if want != got:
                raise ValueError(f"sweep {name} = {want!r}, but the high level of {p.highlevel!r} has {name} = {got!r}: "
                                 f"name the same {name} in both stages' matrix")


def write_results(p: Params, ctx: JobContext, band, budget, chosen, eval_trials, res, max_steps: int, wall_s: float,
                  host: dict, trials_key: str, trials_split: str = "unknown") -> dict:
    """results.json (per-trial records) and trajectories.npz; returns the job summary. host:
    stages.evaluation.host_record's."""
    import numpy as np

    from hwm.maze.results import SweepResults, TrialRecord
    from hwm.maze.env import world_to_cell

    to_cells = lambda xy: [tuple(rc) for rc in np.round(world_to_cell(xy), 4).tolist()]  # noqa: E731
    records = []
    for i, (t, r) in enumerate(zip(chosen, res.records)):
        n = r["steps"] + 1
        sub = res.subgoal_xy[i]
        sub = sub[np.isfinite(sub).all(axis=1)]
        records.append(TrialRecord(
            trial=t.id, layout=t.layout, band=tuple(t.band), distance=t.distance, start=tuple(t.start),
            goal=tuple(t.goal), **r,
            xy=to_cells(res.xy[i, :n]),  # executed path, (row, col) cell units
            subgoals_xy=to_cells(sub) if len(sub) else None,  # decoded first high-level prediction per replan
        ))
    results = SweepResults(
        method=p.method, planner=p.planner, band=tuple(band), budget=budget, params=asdict(p), host=host,
        trials_key=trials_key, split=trials_split, job_key=ctx.key, max_steps=max_steps, eval_wall_s=wall_s,
        batch_replan_s=res.batch_replan_s, batch_sizes=res.batch_sizes, trials=records,
    )
    (ctx.out / "results.json").write_text(results.to_json())
    with open(ctx.out / "trajectories.npz", "wb") as f:
        np.savez(f, xy=res.xy.astype(np.float32), subgoal_xy=res.subgoal_xy.astype(np.float32),
                 hl_plan_xy=res.hl_plan_xy.astype(np.float32), trial_id=np.array([t.id for t in chosen], np.int32),
                 goal_xy=np.stack([tr.goal for tr in eval_trials]).astype(np.float32),
                 meta_json=np.array(json.dumps({"job_key": ctx.key, "method": p.method, "band": list(band),
                                                "coords": "world xy (x = col - 5, y = 5 - row)"})))
    successes = sum(r["success"] for r in res.records)
    return {
        "method": p.method, "planner": p.planner, "band": list(band), "budget": budget, "n": len(chosen),
        "split": trials_split, "successes": int(successes), "success_rate": successes / len(chosen),
        "planning_time_s_mean": float(np.mean([r["planning_time_s"] for r in res.records])),
        "eval_wall_s": round(wall_s, 2), "device": host["device"],
    }
