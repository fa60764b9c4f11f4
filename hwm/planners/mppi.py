"""Model Predictive Path Integral control (Williams et al., 2017) over a learned latent model.

Batched over B episodes and N samples per episode. Each episode keeps its own warm start
(the nominal plan, shifted after execution) and its own seeded generator, so a batch of
episodes plans exactly as the same episodes would one at a time.

One MPPI iteration:
    eps ~ N(0, diag(noise_var))                               # (B, N, T, A)
    a = bound(U + eps)                                         # norm ball and/or box
    S = cost(rollout(z0, a), z_goal)                           # (B, N)
    w = softmax(-(S - min S) / lambda)                         # importance weights
    U <- sum_n w_n a_n                                         # stays inside the (convex) bounds

The planner sees the model only through two callables (the interface shared with CEM):
    rollout_fn(z0 (M, *S), actions (M, T, A)) -> latents (M, T, *S)
    cost_fn(latents (M, T, *S), z_goal (M, *S)) -> (M,)
with M = rows of a chunk of the flattened (B * N) samples; chunks bound the memory a long
horizon needs (M * T * |z| floats).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import torch

RolloutFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
CostFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def bound_actions(
    actions: torch.Tensor,
    max_norm: float | None = None,
    lower: torch.Tensor | None = None,
    upper: torch.Tensor | None = None,
) -> torch.Tensor:
    """Project (..., A) actions: rescale each vector to norm <= max_norm, then clamp per dimension."""
    if max_norm is not None:
        norm = actions.norm(dim=-1, keepdim=True)
        actions = actions * torch.clamp(max_norm / norm.clamp_min(1e-12), max=1.0)
    if lower is not None or upper is not None:
        actions = torch.clamp(actions, min=lower, max=upper)
    return actions


def evaluate_in_chunks(
    rollout_fn: RolloutFn,
    cost_fn: CostFn,
    z0: torch.Tensor,
    actions: torch.Tensor,
    z_goal: torch.Tensor,
    max_floats: int = 2**26,
    max_rows: int = 256,
) -> torch.Tensor:
    """Cost of every sampled sequence.

    z0, z_goal (B, *S); actions (B, N, T, A) -> costs (B, N). The B * N rows are rolled out in
    chunks of at most ``max_rows`` rows (convs on this CPU run fastest at 64-256 rows; 1024 is
    ~40% slower) whose latents hold at most ``max_floats`` floats (2**26 = 256 MiB in float32).
    """
    B, N, T, A = actions.shape
    flat_actions = actions.reshape(B * N, T, A)
    state_size = z0[0].numel()
    rows = max(1, min(B * N, max_rows, max_floats // max(1, T * state_size)))
    costs = []
    for start in range(0, B * N, rows):
        idx = torch.arange(start, min(start + rows, B * N), device=actions.device)
        episode = idx // N  # which episode each sampled row belongs to
        latents = rollout_fn(z0[episode], flat_actions[idx])  # (m, T, *S)
        costs.append(cost_fn(latents, z_goal[episode]))  # (m,)
    return torch.cat(costs).reshape(B, N)


@dataclass
class MPPIConfig:
    samples: int = 250  # N sampled sequences per episode and iteration
    horizon: int = 200  # T planned steps (may be changed per call to plan)
    action_dim: int = 2  # A
    noise_var: float | Sequence[float] = 5.0  # diagonal of the sampling covariance (std = sqrt)
    lam: float = 0.0025  # temperature lambda of the importance weights
    iterations: int = 1  # sampling iterations per replan (the released code: 1)
    max_norm: float | None = 1.0  # rescale each action to norm <= max_norm (None: off)
    lower: Sequence[float] | None = None  # per-dimension clamp (None: off)
    upper: Sequence[float] | None = None
    max_floats: int = 2**26  # memory bound of one rollout chunk, in floats
    max_rows: int = 256  # rows (samples) per rollout chunk
    keep_nominal: bool = False  # sample 0 is the warm start itself (no noise): the plan never gets worse


class WarmStartPlanner:
    """What MPPI and CEM share: per-episode warm starts (the nominal plan, shifted after
    execution), per-episode seeded generators, action bounds, and chunked evaluation."""

    def __init__(self, rollout_fn: RolloutFn, cost_fn: CostFn, config, device: str | torch.device = "cpu"):
        self.rollout_fn, self.cost_fn, self.cfg = rollout_fn, cost_fn, config
        self.device = torch.device(device)
        self.lower, self.upper = self._tensor(config.lower), self._tensor(config.upper)
        self.nominal: torch.Tensor | None = None  # (B, T, A) warm start, one per episode
        self.generators: list[torch.Generator] = []
        self.last_costs: torch.Tensor | None = None  # (B,) cost of the returned plan's best sample

    def _tensor(self, v) -> torch.Tensor | None:
        return None if v is None else torch.as_tensor(v, dtype=torch.float32, device=self.device)

    def reset(self, seeds: Sequence[int]) -> None:
        """Start B episodes: zero nominal plans, one generator per episode."""
        self.generators = []
        for s in seeds:
            g = torch.Generator(device=self.device)
            g.manual_seed(int(s))
            self.generators.append(g)
        self.nominal = torch.zeros(len(seeds), self.cfg.horizon, self.cfg.action_dim, device=self.device)

    def bound(self, actions: torch.Tensor) -> torch.Tensor:
        return bound_actions(actions, self.cfg.max_norm, self.lower, self.upper)

    def _start(self, rows: torch.Tensor | None, horizon: int | None) -> torch.Tensor:
        """Fit the warm start to ``horizon`` (truncate its end or pad zeros); the rows to plan."""
        if self.nominal is None:
            raise RuntimeError("call reset(seeds) before plan")
        B, T, A = self.nominal.shape
        horizon = horizon or T
        if horizon < T:
            self.nominal = self.nominal[:, :horizon]
        elif horizon > T:
            self.nominal = torch.cat([self.nominal, torch.zeros(B, horizon - T, A, device=self.device)], dim=1)
        return torch.arange(B, device=self.device) if rows is None else rows

    def _randn(self, rows: torch.Tensor, T: int) -> torch.Tensor:
        """Standard normal draws from each episode's own generator: (b, N, T, A)."""
        N, A = self.cfg.samples, self.cfg.action_dim
        return torch.stack([torch.randn(N, T, A, generator=self.generators[r], device=self.device)
                            for r in rows.tolist()])

    def _costs(self, z0: torch.Tensor, actions: torch.Tensor, z_goal: torch.Tensor) -> torch.Tensor:
        return evaluate_in_chunks(self.rollout_fn, self.cost_fn, z0, actions, z_goal, self.cfg.max_floats,
                                  self.cfg.max_rows)

    def advance(self, steps: int, rows: torch.Tensor | None = None) -> None:
        """Warm start after executing ``steps`` actions: shift the plan left, pad zeros at the end."""
        if rows is None:
            rows = torch.arange(self.nominal.shape[0], device=self.device)
        U = self.nominal[rows]
        shifted = torch.zeros_like(U)
        if steps < U.shape[1]:
            shifted[:, : U.shape[1] - steps] = U[:, steps:]
        self.nominal[rows] = shifted


class MPPI(WarmStartPlanner):
    """MPPI planner batched over episodes; ``plan`` returns the nominal (B, T, A) sequence."""

    def __init__(self, rollout_fn: RolloutFn, cost_fn: CostFn, config: MPPIConfig, device: str | torch.device = "cpu"):
        super().__init__(rollout_fn, cost_fn, config, device)
        self.noise_std = self._tensor(config.noise_var).sqrt().expand(config.action_dim)  # (A,)

    @torch.no_grad()
    def plan(
        self,
        z0: torch.Tensor,
        z_goal: torch.Tensor,
        rows: torch.Tensor | None = None,
        horizon: int | None = None,
    ) -> torch.Tensor:
        """Improve and return the nominal plans of episodes ``rows`` (default: all).

        z0, z_goal (b, *S) for the b episodes in ``rows``; returns actions (b, T, A).
        """
        rows = self._start(rows, horizon)
        U = self.nominal[rows]  # (b, T, A)
        T = U.shape[1]
        for _ in range(self.cfg.iterations):
            eps = self._randn(rows, T) * self.noise_std
            if self.cfg.keep_nominal:
                eps[:, 0] = 0
            actions = self.bound(U[:, None] + eps)  # (b, N, T, A)
            S = self._costs(z0, actions, z_goal)
            weights = torch.softmax(-(S - S.min(dim=1, keepdim=True).values) / self.cfg.lam, dim=1)  # (b, N)
            # A convex combination of bounded sequences: the nominal stays inside the bounds.
            U = torch.einsum("bn,bnta->bta", weights, actions)
            self.last_costs = S.min(dim=1).values
        self.nominal[rows] = U
        return U
