"""One typed planner spec for every family, built in one place.

A stage turns its own params into a `SamplerSpec` per level and hands hwm the spec, never its
`Params` object: a renamed stage field then breaks the stage's one mapping, where a test sees it,
not hwm at run time. The values have their defaults in the stage's `Params` (one visible place);
here only the technical bounds of a rollout chunk have defaults.

    SamplerSpec  -> build_sampler(spec, rollout, cost, action_dim, ...) -> MPPI | CEM
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

PLANNERS = ("mppi", "cem")


@dataclass(frozen=True)
class SamplerSpec:
    """One level's sampling planner."""

    planner: str  # "mppi" (the maze code) or "cem" (Push-T, Franka)
    samples: int  # sampled sequences per episode and iteration
    horizon: int  # planned steps
    iterations: int  # sampling iterations (MPPI) or refits (CEM) per replan
    std: float  # the sampling std per action dimension (MPPI: sqrt of its covariance's diagonal)
    elites: int = 0  # CEM: samples the Gaussian is refitted to
    var_ema: float = 0.0  # CEM: weight of the previous std in its update
    lam: float = 0.0  # MPPI: temperature of the importance weights
    keep_nominal: bool = False  # MPPI: sample 0 is the warm start itself
    max_floats: int = 2**26  # memory bound of one rollout chunk, in floats
    max_rows: int = 256  # samples per rollout chunk

    def __post_init__(self):
        if self.planner not in PLANNERS:
            raise ValueError(f"planner must be one of {list(PLANNERS)}, got {self.planner!r}")
        if self.planner == "cem" and self.elites < 1:
            raise ValueError("a CEM level needs elites >= 1")


def build_sampler(spec: SamplerSpec, rollout, cost, action_dim: int, *, lower: Sequence[float] | None = None,
                  upper: Sequence[float] | None = None, max_norm: float | None = None,
                  std: Sequence[float] | None = None, device="cpu"):
    """The level's planner over `rollout(z0, actions)` and `cost(states, z_goal)`; actions clamped to
    [lower, upper] per dimension and / or rescaled to norm <= max_norm. `std`: a per-dimension std
    instead of the spec's one (a high level sampling a quarter of its macro-action box)."""
    from hwm.planners.cem import CEM, CEMConfig
    from hwm.planners.mppi import MPPI, MPPIConfig

    common = dict(samples=spec.samples, horizon=spec.horizon, action_dim=action_dim, iterations=spec.iterations,
                  max_norm=max_norm, lower=lower, upper=upper, max_floats=spec.max_floats, max_rows=spec.max_rows)
    if spec.planner == "cem":
        return CEM(rollout, cost, CEMConfig(**common, elites=min(spec.elites, spec.samples), var_ema=spec.var_ema,
                                            init_std=spec.std if std is None else list(std)), device)
    noise_var = spec.std**2 if std is None else [s**2 for s in std]
    return MPPI(rollout, cost, MPPIConfig(**common, noise_var=noise_var, lam=spec.lam, keep_nominal=spec.keep_nominal),
                device)
