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


@dataclass(frozen=True)
class Paired:
    """Two rows on the same trials: how many each solves alone, and the exact McNemar p-value
    (two-sided binomial test of the discordant trials at 1/2)."""

    n: int  # trials both rows planned
    only_a: int
    only_b: int
    both: int
    p_value: float


def paired(a: dict, b: dict) -> Paired:
    """a, b: {trial id: solved} of two rows; compared on the trials both planned."""
    common = sorted(set(a) & set(b))
    only_a = sum(bool(a[t]) and not b[t] for t in common)
    only_b = sum(bool(b[t]) and not a[t] for t in common)
    both = sum(bool(a[t]) and bool(b[t]) for t in common)
    k = only_a + only_b
    p = float(binomtest(only_a, k, 0.5).pvalue) if k else 1.0
    return Paired(len(common), only_a, only_b, both, p)
