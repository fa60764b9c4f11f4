"""Goal-reaching costs in latent space, in the form the planners call them.

    cost(latents (M, T, C, ...), z_goal (M, C, ...)) -> (M,)

Only the first ``obs_channels`` channels count (the observation part of the PLDM state; the
rest are velocity planes). ``None`` uses every channel, e.g. for a latent = state test model.
- ``StepMSECost``: the released code's cost. Per-step MSE to the goal, summed over the last
  ``last_steps`` predicted steps (flat planning: 3) or over all steps (hierarchical levels).
- ``RandomCost``: chance, a goal-blind cost (the ladder's bottom row, every family).
- ``FinalL1Cost``: the paper text's ||z_g - F(a; z_1)||_1 on the final predicted latent
  (mean absolute error, i.e. the L1 norm divided by the latent size, so lambda keeps its scale).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class StepMSECost:
    obs_channels: int | None = 16  # channels that count (None: all)
    last_steps: int | None = None  # sum over the last m steps (None: all steps)

    def __call__(self, latents: torch.Tensor, z_goal: torch.Tensor) -> torch.Tensor:
        c = self.obs_channels
        pred = latents if c is None else latents[:, :, :c]  # (M, T, c, ...)
        goal = (z_goal if c is None else z_goal[:, :c])[:, None]  # (M, 1, c, ...)
        if self.last_steps is not None:
            pred = pred[:, -self.last_steps :]
        per_step = (pred - goal).pow(2).flatten(2).mean(dim=2)  # (M, T')
        return per_step.sum(dim=1)


@dataclass
class FinalL1Cost:
    obs_channels: int | None = 16  # channels that count (None: all)

    def __call__(self, latents: torch.Tensor, z_goal: torch.Tensor) -> torch.Tensor:
        c = self.obs_channels
        final = latents[:, -1] if c is None else latents[:, -1, :c]  # (M, c, ...)
        goal = z_goal if c is None else z_goal[:, :c]
        return (final - goal).abs().flatten(1).mean(dim=1)


class RandomCost:
    """cost(latents (M, T, ...), z_goal) -> (M,) uniform noise from its own generator."""

    def __init__(self, seed: int = 0):
        self.gen = torch.Generator().manual_seed(int(seed) % (2**63))

    def __call__(self, latents: torch.Tensor, z_goal: torch.Tensor) -> torch.Tensor:
        return torch.rand(latents.shape[0], generator=self.gen).to(latents.device)


def make_cost(kind: str, obs_channels: int | None, last_steps: int | None = None):
    """``kind``: "mse" (per-step MSE, last m or all steps) or "l1_final" (paper text)."""
    if kind == "mse":
        return StepMSECost(obs_channels, last_steps)
    if kind == "l1_final":
        return FinalL1Cost(obs_channels)
    raise ValueError(f"unknown cost {kind!r}; expected 'mse' or 'l1_final'")
