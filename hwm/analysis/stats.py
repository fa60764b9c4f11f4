"""Success-rate intervals and Pareto frontiers for the planner sweep.

Clopper–Pearson ("exact") intervals: with n = 20–40 trials per point a Wald interval is far too
narrow near 0% and 100%, which is exactly where the short and long bands sit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

from scipy.stats import binomtest


def clopper_pearson(successes: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Two-sided exact binomial interval for a success rate; (0, 1) when there are no trials."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise ValueError(f"successes={successes} must lie in [0, n={n}]")
    ci = binomtest(int(successes), int(n)).proportion_ci(confidence_level=level, method="exact")
    return float(ci.low), float(ci.high)


@dataclass(frozen=True)
class SuccessStats:
    n: int
    successes: int
    success_rate: float  # successes / n (nan when n = 0)
    ci95: tuple[float, float]


def success_stats(outcomes: Sequence[bool]) -> SuccessStats:
    n = len(outcomes)
    k = int(sum(bool(s) for s in outcomes))
    return SuccessStats(n=n, successes=k, success_rate=k / n if n else float("nan"), ci95=clopper_pearson(k, n))


def pareto_frontier(times: Sequence[float], success: Sequence[float]) -> list[int]:
    """Indices of the points on the success-vs-time frontier, in order of increasing time.

    Sort by time (ties: higher success first) and keep a point only if it raises the best success
    seen so far: every kept point is the fastest way to reach its success rate. Points with an
    unknown (NaN) time or success are left out.
    """
    if len(times) != len(success):
        raise ValueError(f"{len(times)} times but {len(success)} success values")
    known = [i for i in range(len(times)) if not (math.isnan(times[i]) or math.isnan(success[i]))]
    order = sorted(known, key=lambda i: (times[i], -success[i]))
    frontier, best = [], float("-inf")
    for i in order:
        if success[i] > best:
            frontier.append(i)
            best = success[i]
    return frontier
