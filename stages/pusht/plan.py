"""Stage `pusht_plan`: closed-loop Push-T evaluation with the learned world models, one job per
(method, d, budget): the paper's Table (flat DINO-WM-style CEM vs hierarchical CEM).

- `flat`: CEM over `horizon` planned steps of `frameskip` env actions through the low-level
  predictor (hwm.pusht.wm), cost to the goal's latent summed over the predicted steps;
  replanned after each planned step (MPC).
- `hierarchical`: CEM over `hl_horizon` macro-actions (dimension 4, inside the training
  macro-actions' 2nd-98th percentile box) through the high level (hwm.pusht.highlevel)
  toward the goal; its first predicted waypoint is the low-level CEM's subgoal. The high-level
  horizon shrinks as `hl_stride` env steps pass per macro-step; after `hl_stride × hl_horizon`
  steps the low level plans toward the goal itself (hwm.planners.hierarchical). Both methods get
  the same env-step budget, `budget_mult` × d.
- `subgoals`: a ladder row, the flat low level toward the demonstration's own states every
  `via_every` steps (the trials' via_qpos; `budget_mult` × `via_every` env steps each), then the
  goal (hwm.pusht.planning.demo_subgoal_planner): a perfect high level over the learned low level.
Success is tested where an executed chunk of `frameskip` env steps ends, as DINO-WM's MPC tests it;
the any-step figure is kept beside it, named as lenient (hwm.pusht.planning.run_trials).
Observations are rendered and encoded at every replan; the goal's latent is its rendered frame
and its agent position at zero velocity. The cost is the low level's (hwm.pusht.wm.cost):
the success test's distance on the learned pose, or for the keypoint encoder each keypoint weighted
by its predictability (the low level's `kp_weight`); `keypoint_cost: uniform` plans with the plain
keypoint distance instead (the ablation row), `agent_only` with the agent's position alone: no
block in the cost. That baseline
is stronger than chance: on scripted trajectories the agent's goal position lies behind the
block's goal, so walking the agent there pushes the block along (docs/experiments.md).
deps: the stages named by `lowlevel` and `highlevel` (`pusht_train_wm`, `pusht_train_hwm`; the
analyses name theirs, and `hidden` / `macro_dim` / `code_norm` say which of their models a job
plans: checked on load) and the trials stage named by `trials`: the test trials (`pusht_trials`,
every table) or the validation trials (`pusht_trials_val`, where a row's budget, horizon or cost
weights are chosen: hwm.analysis.selection). outs: `results.json` (hwm.pusht.results, the
ceiling's schema).
"""
from __future__ import annotations

from dataclasses import dataclass, field

from stages.api import JobContext

METHODS = ("flat", "hierarchical", "subgoals")
HIER = {"when": {"method": ("hierarchical",)}}
KEYPOINT_COSTS = ("predictability", "uniform", "agent_only")
BUDGET_KEYS = ("samples", "iterations", "horizon", "hl_samples", "hl_iterations", "hl_horizon")


@dataclass
class Params:
    method: str = "flat"
    d: int = 50
    budget: dict[str, int] = field(default_factory=dict)  # overrides of BUDGET_KEYS (matrix axis)
    samples: int = 300  # low-level CEM samples per replan (paper, d = 25: 300)
    iterations: int = 30  # low-level CEM refits per replan (paper: 20-30)
    horizon: int = 5  # low-level planned steps (paper: 5)
    elites: int = 30
    var_ema: float = 0.0  # weight of the previous std in CEM's std update (paper: 0-0.9)
    init_std: float = 0.3  # low level: initial std per action dimension (actions in [-1, 1])
    hl_samples: int = field(default=900, metadata=HIER)  # paper, d = 25: 900
    hl_iterations: int = field(default=20, metadata=HIER)
    hl_horizon: int = field(default=4, metadata=HIER)  # paper: 2 / 4 / 5 for d = 25 / 50 / 75
    hl_elites: int = field(default=10, metadata=HIER)
    hl_stride: int = field(default=11, metadata=HIER)  # env steps per macro-step (mean training gap)
    hl_every: int = field(default=10, metadata=HIER)  # replan the high level every N env steps
    frameskip: int = 5
    budget_mult: float = 2.0  # env-step budget of a trial = budget_mult × d
    max_trials: int = 0  # only the first N trials of this d (0 = all)
    trials: str = "pusht_trials"  # the upstream stage whose trials.json is planned (test, or pusht_trials_val)
    keypoint_cost: str = "predictability"  # keypoint weights of the cost: the model's kp_weight, "uniform" or "agent_only" (none)
    action_box: str = "data"  # the low level's actions: inside the model's data box (PushTWM.action_box) or the "env"'s [-1, 1]
    replicate: int = 0  # the training seed whose models are planned (the `seeds` profile's axis; the report's per-seed table)
    lowlevel: str = "pusht_train_wm"  # the stage whose low level is planned (the analyses: pusht_analysis_train_wm)
    hidden: int = 0  # that low level's predictor width (0: not checked)
    highlevel: str = field(default="pusht_train_hwm", metadata=HIER)  # ... and high level
    macro_dim: int = field(default=0, metadata=HIER)  # its macro-action dimension (0: not checked)
    code_norm: str = field(default="", metadata=HIER)  # its A_psi output ("": not checked)


def planner_spec(p: Params, b: dict):
    """The params and resolved budget `b` as the spec hwm builds the planners from
    (hwm.pusht.planning.PushTPlannerSpec): the one place that reads them for the planner."""
    from hwm.planners.spec import SamplerSpec
    from hwm.pusht.planning import PushTPlannerSpec

    low = SamplerSpec(planner="cem", samples=b["samples"], horizon=b["horizon"], iterations=b["iterations"],
                      std=p.init_std, elites=p.elites, var_ema=p.var_ema)
    high = None
    if p.method == "hierarchical":  # its std: a quarter of the macro-action box, per dimension (the model's)
        high = SamplerSpec(planner="cem", samples=b["hl_samples"], horizon=b["hl_horizon"], iterations=b["hl_iterations"],
                           std=0.0, elites=p.hl_elites, var_ema=p.var_ema)
    return PushTPlannerSpec(low=low, high=high, hl_stride=p.hl_stride, hl_every=p.hl_every, frameskip=p.frameskip)


def run(p: Params, ctx: JobContext) -> dict:
    import numpy as np
    import torch

    from hwm.pusht.env import PushTEnv
    from hwm.pusht.highlevel import load_pusht_hwm
    from hwm.pusht.wm import load_pusht_wm
    from hwm.pusht.planning import build_learned_planner, demo_subgoal_planner, load_split_trials, low_level_cem
    from stages.evaluation import check_choice, resolve_budget
    from stages.pusht.evaluation import evaluate_pusht

    check_choice("method", p.method, METHODS)
    check_choice("keypoint_cost", p.keypoint_cost, KEYPOINT_COSTS)
    check_choice("action_box", p.action_box, ("data", "env"))
    own = [k for k in BUDGET_KEYS if p.method == "hierarchical" or not k.startswith("hl_")]
    b = resolve_budget({k: getattr(p, k) for k in own}, p.budget, BUDGET_KEYS)
    b = {k: b[k] for k in own}  # a flat row ignores hl_ overrides, as before
    torch.set_num_threads(max(1, ctx.threads))
    trials_art = ctx.one(p.trials)
    chosen, split = load_split_trials(trials_art.file("trials.json"), p.d, p.max_trials)
    low, _ = load_pusht_wm(ctx.one(p.lowlevel).file("model.npz"))
    if p.keypoint_cost != "predictability":
        low.kp_weight.fill_(1.0 if p.keypoint_cost == "uniform" else 0.0)
    if p.action_box == "env":
        low.action_box.copy_(torch.tensor([[-1.0, -1.0], [1.0, 1.0]]))
    high = load_pusht_hwm(ctx.one(p.highlevel).file("model.npz"))[0] if p.method == "hierarchical" else None
    check_models(p, low, high)
    max_steps = int(round(p.budget_mult * p.d))
    env = PushTEnv(resolution=low.cfg.image_size)

    @torch.no_grad()
    def encode(obs, qpos, qvel, rows):
        return low.encode(torch.from_numpy(obs), torch.as_tensor(qpos, dtype=torch.float32),
                          torch.as_tensor(qvel[:, :2], dtype=torch.float32))  # the goal's zero velocity is qpos-shaped

    if p.method == "subgoals":  # the demonstration's states, rendered and encoded as the goal is
        planner = demo_subgoal_planner(
            low_level_cem(planner_spec(p, b).low, low.rollout, low.cost, low.cfg.step_action_dim, low.action_box.tolist()),
            chosen,
            lambda q: encode(np.stack([env.render_at(x) for x in q]), q, np.zeros_like(q), None),
            p.budget_mult, p.frameskip, max_steps)
    else:
        planner = build_learned_planner(low, high, planner_spec(p, b), max_steps)
    return evaluate_pusht(p, ctx, chosen, planner, encode, low.cfg.image_size, b, trials_art.key, split, max_steps)


def check_models(p: Params, low, high) -> None:
    """The models a job loaded are the ones its params name (a pipeline that pairs a job with another
    stage's models fails here, not in a table)."""
    checks = [("hidden", p.hidden, low.cfg.hidden, p.lowlevel)]
    if high is not None:
        checks += [("macro_dim", p.macro_dim, high.cfg.macro_dim, p.highlevel),
                   ("code_norm", p.code_norm, getattr(high.cfg, "code_norm", "layernorm"), p.highlevel)]
    for name, want, got, stage in checks:
        if want and want != got:
            raise ValueError(f"pusht_plan {name} = {want!r}, but the model of {stage!r} has {name} = {got!r}: "
                             f"name the same {name} in both stages' matrix")
