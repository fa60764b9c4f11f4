"""Choices made by looking at success are made on validation trials; tables report test trials.

A table row (one method at one distance) may have several candidate configurations: CEM budgets,
horizons, cost weights, planner variants. Picking the best of them on the trials the table
reports makes the row optimistic, so `choose` reads the choice from validation points only and
returns the *test* point of the chosen configuration. A row with one configuration involves no
choice and needs no validation point. Every family's report calls this; it knows no family.

A point is anything with a split ("validation" / "test"), a configuration (hashable), a success
rate and a planning time: the caller says how to read them (`Reading`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Generic, Hashable, Sequence, TypeVar

VALIDATION, TEST = "validation", "test"
P = TypeVar("P")


class SelectionError(ValueError):
    """A choice that would be made on test trials, or cannot be made; one line naming the fix."""


@dataclass(frozen=True)
class Reading(Generic[P]):
    split: Callable[[P], str]
    config: Callable[[P], Hashable]
    rate: Callable[[P], float]
    time: Callable[[P], float]


def choose(test_points: Sequence[P], validation_points: Sequence[P], read: Reading[P], row: str = "row") -> P:
    """The test point of the configuration that did best on validation (ties: less planning time).

    test_points: one row's candidates on test trials; validation_points: any points, those of other
    configurations are ignored. SelectionError if a test candidate is not from test trials, if a
    validation point is not from validation trials, or if a candidate has no validation point."""
    if not test_points:
        raise SelectionError(f"{row}: no test points to choose from")
    wrong = [p for p in test_points if read.split(p) != TEST]
    if wrong:
        raise SelectionError(f"{row}: a table point comes from {read.split(wrong[0])!r} trials; tables report "
                             f"test trials (plan it on the test trials stage)")
    if len({read.config(p) for p in test_points}) != len(test_points):
        raise SelectionError(f"{row}: two test points share one configuration; plan each configuration once")
    if len(test_points) == 1:
        return test_points[0]
    configs = {read.config(p) for p in test_points}
    val = [p for p in validation_points if read.config(p) in configs]
    bad = [p for p in val if read.split(p) != VALIDATION]
    if bad:
        raise SelectionError(f"{row}: a point offered for the choice comes from {read.split(bad[0])!r} trials; "
                             f"choices are made on validation trials")
    seen = {read.config(p) for p in val}
    missing = [c for c in configs if c not in seen]
    if missing:
        raise SelectionError(f"{row}: {len(configs)} configurations and no validation result for {missing[0]}; "
                             f"plan every configuration of the row on the validation trials too")
    best = max(val, key=lambda p: (read.rate(p), -read.time(p)))
    return next(p for p in test_points if read.config(p) == read.config(best))


def chosen_by_row(points: Sequence[P], row_of: Callable[[P], Hashable], read: Reading[P]) -> dict:
    """{row: chosen test point or the SelectionError} for every row that has test points."""
    rows: dict = {}
    for p in points:
        if read.split(p) == TEST:
            rows.setdefault(row_of(p), []).append(p)
    val = [p for p in points if read.split(p) == VALIDATION]
    out = {}
    for row, cands in rows.items():
        try:
            out[row] = choose(cands, [v for v in val if row_of(v) == row], read, str(row))
        except SelectionError as e:
            out[row] = e
    return out
