"""Planners as the maze's sweep builds them: the method's planner over the learned low level, the
simulator (oracle), BFS subgoals or the high level, each level's sampling planner (MPPI or CEM)
built from its `hwm.planners.spec.SamplerSpec`."""
from __future__ import annotations

from dataclasses import dataclass

from hwm.planners.spec import SamplerSpec, build_sampler


@dataclass(frozen=True)
class MazePlannerSpec:
    """What the maze's planners are built from (stages/maze/sweep.py maps its Params onto it)."""

    method: str  # flat | hierarchical | random | oracle | bfs
    low: SamplerSpec  # the flat planner, or the low level toward subgoals (its horizon: low_horizon)
    high: SamplerSpec | None = None  # hierarchical: the high level (its horizon: H_max)
    flat_steps: int = 500  # env-step budget of flat planning
    flat_cost: str = "mse"  # flat / oracle cost: "mse" (code) or "l1_final" (paper text)
    flat_cost_last: int = 3  # "mse" sums the last m steps (0 = all)
    low_cost: str = "mse"  # subgoal cost
    hl_cost: str = "mse"  # high-level cost
    hl_bound_margin: float = 0.1  # macro-action clamp moved this far inside the training percentiles
    hl_project: bool = False  # sampled macro-actions mapped onto the encoder's LayerNorm sphere
    stride: int = 0  # env steps per high-level step (0 = the model's chunk_len)
    hl_horizon_min: int = 3
    final_flat_steps: int = 15
    hl_every: int = 0
    bfs_spacing: int = 2
    prober_frames: int = 400
    channels_last: bool = True


@dataclass
class PlannerSetup:
    planner: object  # FlatPlanner, HierarchicalPlanner or an oracle planner (hwm.planners)
    encode_fn: object  # obs, qpos, qvel, rows -> z (hwm.eval)
    render: bool = True  # does encode_fn need frames
    prober: object = None  # latent -> world xy, for decoding subgoals (hierarchical only)
    sim: object = None  # the oracle's simulator

    def close(self) -> None:
        if self.sim is not None:
            self.sim.close()


def build_planner(p: MazePlannerSpec, low_model, hl_model, layouts: list, goal_cells: list, prober_layouts: dict,
                  render, seed: int, device: str) -> PlannerSetup:
    """The method's planner over the learned low level (or the simulator, for `oracle`).

    hl_model: the high level (hierarchical only); layouts, goal_cells: per trial;
    prober_layouts: name -> rows of the layouts the subgoal prober is fitted on; render: the
    hwm.maze.env.RenderSpec of the training frames."""
    import numpy as np

    from hwm.maze.closed_loop import channels_last_rollout, fit_render_prober, pldm_action_fn, pldm_encode_fn
    from hwm.planners.costs import RandomCost, make_cost
    from hwm.planners.hierarchical import FlatPlanner, HierarchicalConfig, HierarchicalPlanner

    C, A = low_model.obs_channels, low_model.cfg.action_dim
    low_rollout = channels_last_rollout(low_model) if p.channels_last else low_model.rollout
    encode_fn = pldm_encode_fn(low_model, device)

    def low_planner(rollout, cost):
        return build_sampler(p.low, rollout, cost, A, max_norm=1.0, device=device)

    if p.method == "flat":
        cost = make_cost(p.flat_cost, C, p.flat_cost_last or None)
        return PlannerSetup(FlatPlanner(low_planner(low_rollout, cost), max_steps=p.flat_steps), encode_fn)
    if p.method in ("random", "oracle", "bfs"):
        from hwm.maze import oracles

        if p.method == "random":
            planner = low_planner(low_rollout, RandomCost(seed))
            return PlannerSetup(FlatPlanner(planner, max_steps=p.flat_steps), encode_fn)
        if p.method == "oracle":
            sim = oracles.TrueDynamics(layouts, pldm_action_fn(low_model))
            planner = low_planner(sim.rollout, make_cost(p.flat_cost, 2, p.flat_cost_last or None))
            sim_state = lambda obs, qpos, qvel, rows: sim.state(qpos, qvel, np.asarray(rows)).to(device)  # noqa: E731
            return PlannerSetup(FlatPlanner(planner, max_steps=p.flat_steps), sim_state, render=False, sim=sim)
        from hwm.maze.layouts import to_walls

        low = low_planner(low_rollout, make_cost(p.low_cost, C))
        tables = oracles.cell_latents(layouts, encode_fn, render)
        return PlannerSetup(oracles.BFSSubgoalPlanner(low, [to_walls(r) for r in layouts], goal_cells, tables,
                                                      p.bfs_spacing, max_steps=p.flat_steps), encode_fn)
    lower, upper = hl_model.code_low.cpu().numpy(), hl_model.code_high.cpu().numpy()
    if not np.isfinite(lower).all() or not np.isfinite(upper).all():
        raise ValueError("the high-level model has no macro-action bounds (code_low / code_high)")
    mid = (lower + upper) / 2  # a range narrower than twice the margin collapses to its midpoint
    lower, upper = np.minimum(lower + p.hl_bound_margin, mid), np.maximum(upper - p.hl_bound_margin, mid)
    hl_rollout = channels_last_rollout(hl_model) if p.channels_last else hl_model.rollout
    if p.hl_project:
        hl_rollout = on_macro_sphere(hl_model, hl_rollout)
    high = build_sampler(p.high, hl_rollout, make_cost(p.hl_cost, C), hl_model.cfg.code_dim, lower=lower.tolist(),
                         upper=upper.tolist(), device=device)
    low = low_planner(low_rollout, make_cost(p.low_cost, C))
    planner = HierarchicalPlanner(high, low, hl_rollout, HierarchicalConfig(
        stride=p.stride or hl_model.cfg.chunk_len, hl_horizon_max=p.high.horizon,
        hl_horizon_min=p.hl_horizon_min, final_flat_steps=p.final_flat_steps, hl_every=p.hl_every))
    prober = None
    if p.prober_frames:
        prober = fit_render_prober(low_model, prober_layouts, render, p.prober_frames, seed, device)
    return PlannerSetup(planner, encode_fn, prober=prober)


def on_macro_sphere(hl_model, rollout):
    """The rollout with each sampled macro-action first mapped to where the encoder's LayerNorm
    puts its outputs (zero mean, unit variance before the affine), i.e. back into distribution."""
    norm = hl_model.action_encoder.norm

    def projected(z0, codes):
        x = (codes - norm.bias) / norm.weight
        x = (x - x.mean(-1, keepdim=True)) / (x.var(-1, unbiased=False, keepdim=True) + norm.eps).sqrt()
        return rollout(z0, x * norm.weight + norm.bias)
    return projected

