"""The learned Franka planners' assembly: the hierarchical one over the HWM high level."""
from __future__ import annotations

from hwm.planners.hierarchical import HierarchicalConfig, HierarchicalPlanner


def receding_hierarchy(high_cem, low_cem, high_rollout, horizon: int, max_steps: int, hl_every: int) -> HierarchicalPlanner:
    """The high level replanned toward the goal over a constant `horizon` of macro-steps for the whole
    budget, its first predicted waypoint the low level's subgoal (no final flat phase: a flat
    planner parks on these tasks). In HierarchicalConfig's terms: one phase of `max_steps` (stride =
    the budget, H_max = 1) with the horizon floored at `horizon`; the high level's warm start is
    its last plan, unshifted."""
    cfg = HierarchicalConfig(stride=max_steps, hl_horizon_max=1, hl_horizon_min=horizon, final_flat_steps=0,
                             hl_every=hl_every)
    planner = HierarchicalPlanner(high_cem, low_cem, high_rollout, cfg)
    planner.max_steps = max_steps
    return planner
