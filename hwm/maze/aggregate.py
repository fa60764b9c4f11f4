"""Sweep records to evaluated points: success statistics per point, the missing points, the best ones.

A point is one method at one budget on one distance band; methods are grouped as the report
shows them (``method_name``: a CEM sweep point is its own method, e.g. "flat/cem").
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from hwm.maze.artifacts import SweepRecord
from hwm.analysis.selection import TEST, VALIDATION, Reading, SelectionError, choose
from hwm.maze.results import TrialRecord
from hwm.analysis.stats import clopper_pearson


@dataclass
class Point:
    """One evaluated sweep point (method × band × budget) with its success statistics."""

    method: str
    band: tuple[int, int]
    budget: dict[str, int]
    n: int
    successes: int
    success_rate: float
    ci95: tuple[float, float]
    planning_time_s_mean: float
    host: dict[str, Any]
    trials_ref: str  # the trials artifact key
    split: str  # "validation" or "test": tables and plots show test points, choices read validation ones
    profile: str
    artifact: str  # the sweep artifact key
    trials: list[TrialRecord]
    trials_stage: str = "trials"  # the trials stage the sweep job read (its params' `trials`)

    @property
    def host_class(self) -> tuple:
        """Times are comparable only within one CPU model, thread count and device (and GPU model)."""
        return tuple(str(self.host.get(k, "?")) for k in ("cpu", "threads", "device", "gpu"))


def evaluate_points(sweeps: list[SweepRecord], profile: str = "?") -> tuple[list[Point], list[dict]]:
    """Success statistics per sweep artifact; returns (points, problems) with one problem per
    artifact whose results could not be used."""
    points, problems = [], []
    for rec in sweeps:
        res = rec.results
        if res is None:
            problems.append({"artifact": rec.key, "params": rec.params, "problem": rec.error or "no results.json"})
            continue
        k = sum(t.success for t in res.trials)
        n = len(res.trials)
        points.append(Point(
            method=method_name(res.method, res.planner), band=res.band, budget=dict(res.budget),
            n=n, successes=k, success_rate=k / n if n else float("nan"), ci95=clopper_pearson(k, n),
            planning_time_s_mean=float(np.mean([t.planning_time_s for t in res.trials])) if n else float("nan"),
            host=res.host, trials_ref=res.trials_key, split=res.split, profile=profile, artifact=rec.key, trials=res.trials,
            trials_stage=str(res.params.get("trials", "trials")),
        ))
        if n == 0:
            problems.append({"artifact": rec.key, "params": rec.params, "problem": "results.json has no trials"})
    points.sort(key=lambda p: (p.band, p.method, sorted(p.budget.items())))  # samples 70 < 250 < 1000
    return points, problems


def _budget_matches(expected: dict[str, Any], actual: dict[str, Any]) -> bool:
    """An expected budget names the swept keys; the stored budget may hold more (resolved defaults)."""
    return all(k in actual and actual[k] == v for k, v in expected.items())


def method_name(method: str, planner: str | None) -> str:
    """A sweep point's method as the report groups it: MPPI (the maze default) keeps the bare
    name, another sampler is its own method with its own rows and curve (e.g. "flat/cem")."""
    return method if planner in (None, "mppi") else f"{method}/{planner}"


def find_missing(expected: list[dict] | None, points: list[Point]) -> tuple[list[dict], str]:
    """Expected sweep points with no evaluated point, and where the expected list came from.

    Without a list, the report ran inside a full run, which hands it every planned point: none is
    missing. (It used to guess a full method × band × budget grid and listed points a profile
    never planned, such as `small`'s flat CEM on the long bands.)
    """
    if expected is None:
        return [], "a full run (every planned point is an input)"
    source = "given by the pipeline (expected_inputs)"
    missing = []
    for e in expected:
        band = _band(e["band"])
        method = method_name(e["method"], e.get("planner"))
        stage = e.get("trials", "trials")
        if not any(p.method == method and p.band == band and p.trials_stage == stage
                   and _budget_matches(e.get("budget") or {}, p.budget) for p in points):
            missing.append({"method": method, "band": list(band), "budget": e.get("budget") or {},
                            **({"trials": stage} if stage != "trials" else {})})
    return missing, source


READ = Reading(split=lambda p: p.split, config=lambda p: json.dumps(p.budget, sort_keys=True),
               rate=lambda p: p.success_rate, time=lambda p: _finite_or_inf(p.planning_time_s_mean))


def _choose(points: list[Point]) -> tuple[Point | None, str]:
    """(the row's chosen test point, or None and why: no test point, or the selection's refusal)."""
    test = [p for p in points if p.n > 0 and p.split == TEST]
    if not test:
        return None, "not evaluated"
    try:
        return choose(test, [p for p in points if p.n > 0 and p.split == VALIDATION], READ), ""
    except SelectionError as e:
        return None, f"not chosen ({e})"


def best_point(points: list[Point]) -> Point | None:
    """One row's (one method on one band) test point: its budget chosen on the row's validation points
    when it has several (hwm.analysis.selection; ties go to the faster); None if it has no test point
    or the choice cannot be made (`choice_problem` says why)."""
    return _choose(points)[0]


def choice_problem(points: list[Point]) -> str:
    """Why `best_point` is None: no test point, or the selection's one-line refusal ("" if it is not)."""
    return _choose(points)[1]


def _finite_or_inf(t: float) -> float:
    return t if math.isfinite(t) else float("inf")


def best_within_time(points: list[Point], time_limit: float) -> Point | None:
    """Among the test points whose mean planning time does not exceed ``time_limit`` (same host class),
    the budget chosen on validation (the validation points of those budgets)."""
    fast = [p for p in points if p.split == TEST and math.isfinite(p.planning_time_s_mean)
            and p.planning_time_s_mean <= time_limit]
    budgets = {READ.config(p) for p in fast}
    return best_point(fast + [p for p in points if p.split == VALIDATION and READ.config(p) in budgets])


def _band(x: Any) -> tuple[int, int]:
    lo, hi = x
    return int(lo), int(hi)
