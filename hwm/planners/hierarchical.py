"""Flat and top-down hierarchical receding-horizon planners (paper §2.1).

Both expose what closed-loop evaluation calls, batched over episodes (``rows`` index them):
    reset(seeds); plan(z, z_goal, t, rows) -> PlanOutput; advance(k, rows); max_steps

Hierarchical planning at env step t (all episodes of a batch move in lockstep):
    H = max(H_min, ceil((stride * H_max - t) / stride))        # shrinking high-level horizon
    l* = high-level MPPI over H macro-actions toward z_goal     # (b, H, M)
    z~_1..H = F2(l*; z)                                          # high-level predictions
    a*  = low-level MPPI toward the subgoal z~_1                # (b, h, A)
After the hierarchical phase (t >= stride * H_max) the released code plans flat toward the true
goal for ``final_flat_steps`` more steps (0 gives the paper-text variant without that phase).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, Sequence

import torch

from hwm.planners.mppi import RolloutFn


class SequencePlanner(Protocol):
    """MPPI or CEM: a batched optimiser of action sequences with per-episode warm starts."""

    nominal: torch.Tensor | None

    def reset(self, seeds: Sequence[int]) -> None: ...

    def plan(self, z0: torch.Tensor, z_goal: torch.Tensor, rows: torch.Tensor | None = None, horizon: int | None = None) -> torch.Tensor: ...

    def advance(self, steps: int, rows: torch.Tensor | None = None) -> None: ...


@dataclass
class PlanOutput:
    actions: torch.Tensor  # (b, h, A) primitive actions, normalised units
    subgoal: torch.Tensor | None = None  # (b, *S) the low-level target (hierarchical phase only)
    hl_latents: torch.Tensor | None = None  # (b, H, *S) the high-level predictions


class FlatPlanner:
    """Single-level MPC: the low-level planner toward the goal latent."""

    def __init__(self, low: SequencePlanner, max_steps: int = 500):
        self.low, self.max_steps = low, max_steps

    def reset(self, seeds: Sequence[int]) -> None:
        self.low.reset(seeds)

    def plan(self, z: torch.Tensor, z_goal: torch.Tensor, t: int, rows: torch.Tensor) -> PlanOutput:
        return PlanOutput(self.low.plan(z, z_goal, rows))

    def advance(self, steps: int, rows: torch.Tensor) -> None:
        self.low.advance(steps, rows)


@dataclass
class HierarchicalConfig:
    stride: int = 10  # low-level steps per high-level step (waypoint spacing in training)
    hl_horizon_max: int = 25  # H_max: the hierarchical phase lasts stride * H_max env steps
    hl_horizon_min: int = 3  # floor of the shrinking horizon
    final_flat_steps: int = 15  # flat steps toward the true goal afterwards (released code: 15)
    hl_every: int = 0  # replan the high level only when this many env steps passed (0: at every replan)


def high_level_horizon(t: int, cfg: HierarchicalConfig) -> int:
    """H = ceil((stride * H_max - t) / stride), floored at H_min."""
    return max(cfg.hl_horizon_min, math.ceil((cfg.stride * cfg.hl_horizon_max - t) / cfg.stride))


class HierarchicalPlanner:
    """High-level planner over macro-actions sets the subgoal of the low-level planner."""

    def __init__(
        self,
        high: SequencePlanner,
        low: SequencePlanner,
        hl_rollout_fn: RolloutFn,
        config: HierarchicalConfig,
    ):
        self.high, self.low, self.hl_rollout_fn, self.cfg = high, low, hl_rollout_fn, config
        self.max_steps = config.stride * config.hl_horizon_max + config.final_flat_steps
        self.macro_step: torch.Tensor | None = None  # (B,) t // stride at each episode's last high-level plan
        self._kept: dict[int, tuple[int, torch.Tensor, torch.Tensor]] = {}  # row -> (t, subgoal, hl plan)

    def reset(self, seeds: Sequence[int]) -> None:
        # Distinct streams for the two levels from one seed per episode.
        self.high.reset([int(s) * 2 + 1 for s in seeds])
        self.low.reset([int(s) * 2 for s in seeds])
        self.macro_step = torch.zeros(len(seeds), dtype=torch.long)
        self._kept = {}

    def plan(self, z: torch.Tensor, z_goal: torch.Tensor, t: int, rows: torch.Tensor) -> PlanOutput:
        if t >= self.cfg.stride * self.cfg.hl_horizon_max:  # final flat phase toward the true goal
            return PlanOutput(self.low.plan(z, z_goal, rows))
        if self.cfg.hl_every and all(int(r) in self._kept and t - self._kept[int(r)][0] < self.cfg.hl_every
                                     for r in rows.tolist()):
            subgoal = torch.stack([self._kept[int(r)][1] for r in rows.tolist()])
            return PlanOutput(self.low.plan(z, subgoal, rows), subgoal, None)
        # Warm start: drop the macro-actions whose stride has elapsed since the last high-level plan.
        elapsed = t // self.cfg.stride - self.macro_step[rows.cpu()]
        for n in elapsed.unique().tolist():
            if n > 0:
                self.high.advance(n, rows[(elapsed == n).to(rows.device)])
        self.macro_step[rows.cpu()] = t // self.cfg.stride
        macro_actions = self.high.plan(z, z_goal, rows, horizon=high_level_horizon(t, self.cfg))  # (b, H, M)
        hl_latents = self.hl_rollout_fn(z, macro_actions)  # (b, H, *S)
        subgoal = hl_latents[:, 0]  # the first high-level prediction is the low-level target
        if self.cfg.hl_every:
            for i, r in enumerate(rows.tolist()):
                self._kept[int(r)] = (t, subgoal[i], hl_latents[i])
        return PlanOutput(self.low.plan(z, subgoal, rows), subgoal, hl_latents)

    def advance(self, steps: int, rows: torch.Tensor) -> None:
        self.low.advance(steps, rows)
