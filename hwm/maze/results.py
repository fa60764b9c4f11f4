"""The sweep's results.json (format ``hwm-sweep-results/1``): one schema for its writer and its readers.

``stages/maze/sweep.py`` writes a :class:`SweepResults`; the report reads it back with
:meth:`SweepResults.from_json`, which checks the format string and every field (presence, JSON
type, no unknown names) and raises a one-line ValueError naming the file and the field.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from typing import Any

from hwm.analysis.schema import check_record

RESULTS_FORMAT = "hwm-sweep-results/2"  # /2: the trials' split, the any-step success beside the rule's


@dataclass
class TrialRecord:
    """One closed-loop trial: the trial drawn (``hwm.maze.trials``), then what ``hwm.eval`` measured."""

    trial: int  # the trial's id in trials.json
    layout: str
    band: tuple[int, int]  # the BFS distance band it was drawn for
    distance: int  # BFS cell distance start -> goal
    start: tuple[float, float]  # (row, col) cell units
    goal: tuple[float, float]
    success: bool  # the maze's rule: at any env step (its reference's own; hwm.eval success_at="step")
    steps_to_success: int | None
    success_any_step: bool  # the same as `success` here; the field every family's records carry
    steps: int  # env steps executed
    final_distance: float  # world units, to the goal
    planning_time_s: float  # this trial's share of the batched replans
    replan_times_s: list[float]
    seed: int  # the planner's randomness of this trial
    xy: list[tuple[float, float]]  # executed path, (row, col) cell units
    subgoals_xy: list[tuple[float, float]] | None  # decoded first high-level prediction per replan


@dataclass
class SweepResults:
    """One sweep job: a method at one budget on one band, every trial, and where it ran."""

    method: str  # flat, hierarchical or a reference row (stages/maze/sweep.py METHODS)
    planner: str  # the sampler of both levels: mppi or cem
    band: tuple[int, int]
    budget: dict[str, int]  # the method's budget keys plus every key the sweep's matrix set
    params: dict[str, Any]  # the job's resolved params
    host: dict[str, Any]  # cpu, cores, hostname, platform, threads, device (and gpu)
    trials_key: str  # the trials artifact the trials came from
    split: str  # "validation" or "test" (the trials file's meta.split; hwm.analysis.selection)
    job_key: str
    max_steps: int  # env-step budget of one trial
    eval_wall_s: float
    batch_replan_s: list[float]  # wall time of each batched replan
    batch_sizes: list[int]  # trials planned in each replan
    trials: list[TrialRecord]

    def to_json(self) -> str:
        return json.dumps({"format": RESULTS_FORMAT, **asdict(self)}) + "\n"

    @classmethod
    def from_json(cls, text: str, source: str = "results.json") -> SweepResults:
        """Parse and check a results.json; ValueError (one line, starting with ``source``) if it does not fit."""
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"{source}: not JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
        if not isinstance(doc, dict):
            raise ValueError(f"{source}: expected a JSON object, got {_json_type(doc)}")
        if doc.get("format") != RESULTS_FORMAT:
            raise ValueError(f"{source}: format {doc.get('format')!r}, expected {RESULTS_FORMAT!r}")
        try:
            return check_record(cls, {k: v for k, v in doc.items() if k != "format"})
        except ValueError as e:
            raise ValueError(f"{source}: {e}") from None
