"""A high level's sampler over its macro-actions (hwm.models.macro.MacroWM), built one way for every family."""
from __future__ import annotations

from hwm.planners.spec import SamplerSpec, build_sampler


def macro_cem(spec: SamplerSpec, high, cost):
    """CEM over `high`'s macro-actions, kept inside the box of its training macro-actions
    (code_low / code_high) and sampling a quarter of the box's width per dimension."""
    lo, hi = high.code_low.tolist(), high.code_high.tolist()
    return build_sampler(spec, high.rollout, cost, len(lo), lower=lo, upper=hi, std=[(h - l) / 4 for l, h in zip(lo, hi)])
