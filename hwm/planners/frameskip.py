"""A planner whose one planned action is `frameskip` env actions (DINO-WM plans Push-T with a
frameskip of 5: A = 2 × 5). hwm.eval counts env steps; this adapter converts in both directions."""
from __future__ import annotations

from typing import Sequence

import torch

from hwm.planners.hierarchical import PlanOutput


class Frameskip:
    def __init__(self, planner, frameskip: int):
        self.planner, self.frameskip = planner, frameskip
        self.max_steps = planner.max_steps  # env steps
        if hasattr(planner, "observe"):  # oracle planners read the true state (hwm.eval calls it)
            self.observe = planner.observe

    def reset(self, seeds: Sequence[int]) -> None:
        self.planner.reset(seeds)

    def plan(self, z: torch.Tensor, z_goal: torch.Tensor, t: int, rows: torch.Tensor) -> PlanOutput:
        out = self.planner.plan(z, z_goal, t, rows)
        b, T, A = out.actions.shape  # (b, T, frameskip * a) -> (b, T * frameskip, a)
        return PlanOutput(out.actions.reshape(b, T * self.frameskip, A // self.frameskip), out.subgoal, out.hl_latents)

    def advance(self, steps: int, rows: torch.Tensor) -> None:
        if steps % self.frameskip:
            raise ValueError(f"replan every multiple of the frameskip ({self.frameskip} env steps), not {steps}")
        self.planner.advance(steps // self.frameskip, rows)
