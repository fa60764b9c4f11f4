"""Cross-Entropy Method planner (the paper's Push-T / Franka planner), MPPI's interface.

Per replan and episode, a factorised Gaussian over action sequences is refitted to the elites
(lowest-cost samples) for a fixed number of iterations:
    a ~ N(mean, std^2), bounded                                # (B, N, T, A)
    elites = the n_elites lowest costs
    mean <- mean(elites)
    std  <- var_ema * std + (1 - var_ema) * std(elites)        # "Var EMA": avoids early collapse
The returned plan is the mean; its shifted copy warm-starts the next replan (std restarts).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

from hwm.planners.mppi import CostFn, RolloutFn, WarmStartPlanner


@dataclass
class CEMConfig:
    samples: int = 300  # N sampled sequences per episode and iteration
    horizon: int = 5  # T planned steps (may be changed per call to plan)
    action_dim: int = 2  # A
    elites: int = 30  # samples the Gaussian is refitted to
    iterations: int = 30  # refits per replan
    var_ema: float = 0.0  # weight of the previous std in the std update
    init_std: float | Sequence[float] = 1.0  # std at the start of each replan
    max_norm: float | None = None  # rescale each action to norm <= max_norm (None: off)
    lower: Sequence[float] | None = None  # per-dimension clamp (None: off)
    upper: Sequence[float] | None = None
    max_floats: int = 2**26  # memory bound of one rollout chunk, in floats
    max_rows: int = 256  # rows (samples) per rollout chunk


class CEM(WarmStartPlanner):
    """CEM planner batched over episodes; same ``reset / plan / advance`` as ``MPPI``."""

    def __init__(self, rollout_fn: RolloutFn, cost_fn: CostFn, config: CEMConfig, device: str | torch.device = "cpu"):
        super().__init__(rollout_fn, cost_fn, config, device)
        self.init_std = self._tensor(config.init_std).expand(config.action_dim)  # (A,)

    @torch.no_grad()
    def plan(
        self,
        z0: torch.Tensor,
        z_goal: torch.Tensor,
        rows: torch.Tensor | None = None,
        horizon: int | None = None,
    ) -> torch.Tensor:
        """Refit and return the mean plans of episodes ``rows``: z0, z_goal (b, *S) -> (b, T, A)."""
        rows = self._start(rows, horizon)
        mean = self.bound(self.nominal[rows])  # (b, T, A)
        b, T, A = mean.shape
        std = self.init_std.expand(b, T, A).clone()
        for _ in range(self.cfg.iterations):
            actions = self.bound(mean[:, None] + std[:, None] * self._randn(rows, T))  # (b, N, T, A)
            S = self._costs(z0, actions, z_goal)
            elite_idx = S.topk(self.cfg.elites, dim=1, largest=False).indices  # (b, E)
            elites = torch.gather(actions, 1, elite_idx[:, :, None, None].expand(-1, -1, T, A))  # (b, E, T, A)
            mean = elites.mean(dim=1)
            std = self.cfg.var_ema * std + (1 - self.cfg.var_ema) * elites.std(dim=1, unbiased=False)
            self.last_costs = S.min(dim=1).values
        self.nominal[rows] = mean
        return mean
