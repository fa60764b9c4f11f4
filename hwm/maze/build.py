"""Planners as the sweep builds them: the method's planner over the learned low level, the
simulator (oracle), BFS subgoals or the high level, each level's sampling planner (MPPI or CEM)."""
from __future__ import annotations

from dataclasses import dataclass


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


def build_planner(p, b: dict, low_model, hl_model, layouts: list, goal_cells: list, prober_layouts: dict,
                  render, seed: int, device: str) -> PlannerSetup:
    """The method's planner over the learned low level (or the simulator, for `oracle`).

    p: the sweep's params (stages/maze/sweep.py Params: method, planner, costs, noise, ...); b: the
    resolved budget; hl_model: the high level (hierarchical only); layouts, goal_cells: per trial;
    prober_layouts: name -> rows of the layouts the subgoal prober is fitted on; render: the
    hwm.maze.env.RenderSpec of the training frames."""
    import numpy as np

    from hwm.maze.closed_loop import channels_last_rollout, fit_render_prober, pldm_action_fn, pldm_encode_fn
    from hwm.planners.costs import make_cost
    from hwm.planners.hierarchical import FlatPlanner, HierarchicalConfig, HierarchicalPlanner

    C, A = low_model.obs_channels, low_model.cfg.action_dim
    low_rollout = channels_last_rollout(low_model) if p.channels_last else low_model.rollout
    encode_fn = pldm_encode_fn(low_model, device)

    def low_planner(rollout, cost, horizon):
        return sampler(p, rollout, cost, b["samples"], horizon, A, p.noise_var, device, max_norm=1.0, level="low")

    if p.method == "flat":
        cost = make_cost(p.flat_cost, C, p.flat_cost_last or None)
        return PlannerSetup(FlatPlanner(low_planner(low_rollout, cost, b["horizon"]), max_steps=p.flat_steps), encode_fn)
    if p.method in ("random", "oracle", "bfs"):
        from hwm.maze import oracles

        if p.method == "random":
            planner = low_planner(low_rollout, oracles.RandomCost(seed), b["horizon"])
            return PlannerSetup(FlatPlanner(planner, max_steps=p.flat_steps), encode_fn)
        if p.method == "oracle":
            sim = oracles.TrueDynamics(layouts, pldm_action_fn(low_model))
            planner = low_planner(sim.rollout, make_cost(p.flat_cost, 2, p.flat_cost_last or None), b["horizon"])
            sim_state = lambda obs, qpos, qvel, rows: sim.state(qpos, qvel, np.asarray(rows)).to(device)  # noqa: E731
            return PlannerSetup(FlatPlanner(planner, max_steps=p.flat_steps), sim_state, render=False, sim=sim)
        from hwm.maze.layouts import to_walls

        low = low_planner(low_rollout, make_cost(p.low_cost, C), b["low_horizon"])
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
    high = sampler(p, hl_rollout, make_cost(p.hl_cost, C), b["hl_samples"], b["hl_horizon_max"], hl_model.cfg.code_dim,
                   p.hl_noise_var, device, lower=lower.tolist(), upper=upper.tolist(), level="high")
    low = low_planner(low_rollout, make_cost(p.low_cost, C), b["low_horizon"])
    planner = HierarchicalPlanner(high, low, hl_rollout, HierarchicalConfig(
        stride=p.stride or hl_model.cfg.chunk_len, hl_horizon_max=b["hl_horizon_max"],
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


def sampler(p, rollout, cost, samples, horizon, action_dim, noise_var, device, max_norm=None, lower=None,
            upper=None, level="low"):
    """One level's sampling planner: MPPI (noise_var = sampling covariance) or CEM (std = sqrt)."""
    from hwm.planners.cem import CEM, CEMConfig
    from hwm.planners.mppi import MPPI, MPPIConfig

    if p.planner == "cem":
        return CEM(rollout, cost, CEMConfig(
            samples=samples, horizon=horizon, action_dim=action_dim, elites=min(p.cem_elites, samples),
            iterations=p.cem_iterations, var_ema=p.cem_var_ema, init_std=noise_var ** 0.5, max_norm=max_norm,
            lower=lower, upper=upper, max_floats=p.max_floats, max_rows=p.max_rows), device)
    return MPPI(rollout, cost, MPPIConfig(
        samples=samples, horizon=horizon, action_dim=action_dim, noise_var=noise_var, lam=p.lam,
        iterations=p.iterations, max_norm=max_norm, lower=lower, upper=upper, max_floats=p.max_floats,
        max_rows=p.max_rows, keep_nominal=p.keep_nominal in (level, "both")), device)
