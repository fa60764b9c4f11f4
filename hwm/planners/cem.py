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

from hwm.planners.mppi import CostFn, RolloutFn, bound_actions, evaluate_in_chunks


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


class CEM:
    """CEM planner batched over episodes; same ``reset / plan / advance`` as ``MPPI``."""

    def __init__(self, rollout_fn: RolloutFn, cost_fn: CostFn, config: CEMConfig, device: str | torch.device = "cpu"):
        self.rollout_fn, self.cost_fn, self.cfg = rollout_fn, cost_fn, config
        self.device = torch.device(device)
        as_tensor = lambda v: None if v is None else torch.as_tensor(v, dtype=torch.float32, device=self.device)
        self.init_std = as_tensor(config.init_std).expand(config.action_dim)  # (A,)
        self.lower, self.upper = as_tensor(config.lower), as_tensor(config.upper)
        self.nominal: torch.Tensor | None = None  # (B, T, A) mean plan, one per episode
        self.generators: list[torch.Generator] = []
        self.last_costs: torch.Tensor | None = None

    def reset(self, seeds: Sequence[int]) -> None:
        self.generators = []
        for s in seeds:
            g = torch.Generator(device=self.device)
            g.manual_seed(int(s))
            self.generators.append(g)
        self.nominal = torch.zeros(len(seeds), self.cfg.horizon, self.cfg.action_dim, device=self.device)

    def bound(self, actions: torch.Tensor) -> torch.Tensor:
        return bound_actions(actions, self.cfg.max_norm, self.lower, self.upper)

    def _fit_horizon(self, horizon: int) -> None:
        B, T, A = self.nominal.shape
        if horizon < T:
            self.nominal = self.nominal[:, :horizon]
        elif horizon > T:
            self.nominal = torch.cat([self.nominal, torch.zeros(B, horizon - T, A, device=self.device)], dim=1)

    @torch.no_grad()
    def plan(
        self,
        z0: torch.Tensor,
        z_goal: torch.Tensor,
        rows: torch.Tensor | None = None,
        horizon: int | None = None,
    ) -> torch.Tensor:
        """Refit and return the mean plans of episodes ``rows``: z0, z_goal (b, *S) -> (b, T, A)."""
        if self.nominal is None:
            raise RuntimeError("call reset(seeds) before plan")
        self._fit_horizon(horizon or self.nominal.shape[1])
        if rows is None:
            rows = torch.arange(self.nominal.shape[0], device=self.device)
        mean = self.bound(self.nominal[rows])  # (b, T, A)
        b, T, A = mean.shape
        N = self.cfg.samples
        std = self.init_std.expand(b, T, A).clone()
        for _ in range(self.cfg.iterations):
            eps = torch.stack([torch.randn(N, T, A, generator=self.generators[r], device=self.device) for r in rows.tolist()])
            actions = self.bound(mean[:, None] + std[:, None] * eps)  # (b, N, T, A)
            S = evaluate_in_chunks(self.rollout_fn, self.cost_fn, z0, actions, z_goal, self.cfg.max_floats,
                                   self.cfg.max_rows)
            elite_idx = S.topk(self.cfg.elites, dim=1, largest=False).indices  # (b, E)
            elites = torch.gather(actions, 1, elite_idx[:, :, None, None].expand(-1, -1, T, A))  # (b, E, T, A)
            mean = elites.mean(dim=1)
            std = self.cfg.var_ema * std + (1 - self.cfg.var_ema) * elites.std(dim=1, unbiased=False)
            self.last_costs = S.min(dim=1).values
        self.nominal[rows] = mean
        return mean

    def advance(self, steps: int, rows: torch.Tensor | None = None) -> None:
        """Warm start after executing ``steps`` actions: shift the mean left, pad zeros at the end."""
        if rows is None:
            rows = torch.arange(self.nominal.shape[0], device=self.device)
        U = self.nominal[rows]
        shifted = torch.zeros_like(U)
        if steps < U.shape[1]:
            shifted[:, : U.shape[1] - steps] = U[:, steps:]
        self.nominal[rows] = shifted
