"""The sweep's results.json (format ``hwm-sweep-results/1``): one schema for its writer and its readers.

``stages/maze/sweep.py`` writes a :class:`SweepResults`; the report reads it back with
:meth:`SweepResults.from_json`, which checks the format string and every field (presence, JSON
type, no unknown names) and raises a one-line ValueError naming the file and the field.
"""
from __future__ import annotations

import functools
import json
import types
import typing
from dataclasses import asdict, dataclass, fields, is_dataclass
from typing import Any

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
            return _record(cls, {k: v for k, v in doc.items() if k != "format"}, "")
        except ValueError as e:
            raise ValueError(f"{source}: {e}") from None


# -- checking decoded JSON against the dataclasses' annotations ------------------------------
@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def check_record(cls: type, value: Any, where: str = "") -> Any:
    """`value` (parsed JSON) as the dataclass `cls`, field by field: presence, JSON type, no unknown
    names; ValueError (one line naming the field) otherwise. The results schemas of every family use it."""
    return _record(cls, value, where)


def _record(cls: type, value: Any, where: str) -> Any:
    prefix = f"{where}: " if where else ""
    if not isinstance(value, dict):
        raise ValueError(f"{prefix}expected an object, got {_json_type(value)}")
    names = [f.name for f in fields(cls)]
    unknown = [k for k in value if k not in names]
    if unknown:
        raise ValueError(f"{prefix}unknown field {unknown[0]!r}")
    missing = [n for n in names if n not in value]
    if missing:
        raise ValueError(f"{prefix}missing field {missing[0]!r}")
    hints = _hints(cls)
    return cls(**{n: _parse(value[n], hints[n], f"{where}.{n}" if where else n) for n in names})


def _parse(value: Any, hint: Any, where: str) -> Any:
    """``value`` as ``hint`` types it (JSON lists become tuples where the hint says tuple)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _parse(value, inner, where)
    if is_dataclass(hint):
        return _record(hint, value, where)
    if origin is list and isinstance(value, list):
        return [_parse(v, args[0], f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is tuple and isinstance(value, list) and len(value) == len(args):
        return tuple(_parse(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin is dict and isinstance(value, dict):
        return {k: _parse(v, args[1], f"{where}.{k}") for k, v in value.items()}
    if hint in (int, float, str, bool) and _is_json(value, hint):
        return value
    raise ValueError(f"{where}: expected {_hint_name(hint)}, got {_json_type(value)}")


def _is_json(value: Any, hint: type) -> bool:
    if hint is bool or isinstance(value, bool):
        return hint is bool and isinstance(value, bool)
    if hint is float:  # JSON does not tell 2 from 2.0
        return isinstance(value, (int, float))
    return isinstance(value, hint)


def _hint_name(hint: Any) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is tuple:
        return "[" + ", ".join(_hint_name(a) for a in args) + "]"
    return {list: "a list", dict: "an object"}.get(origin) or getattr(hint, "__name__", str(hint))


def _json_type(value: Any) -> str:
    names = {bool: "a boolean", int: "a number", float: "a number", str: "a string", list: "a list", dict: "an object"}
    return "null" if value is None else names.get(type(value), type(value).__name__)
