"""The Push-T sweep's results.json (format ``hwm-pusht-results/1``): one schema for
``stages/pusht/sweep.py`` (writer) and ``stages/pusht/report.py`` (reader), checked field by
field like the maze's (``hwm.maze.results``)."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from typing import Any

from hwm.analysis.schema import check_record

PUSHT_RESULTS_FORMAT = "hwm-pusht-results/2"  # /2: success tested where chunks end, the trials' split


@dataclass
class PushTTrialRecord:
    trial: int  # the trial's id in trials.json
    d: int  # env steps between start and goal on the source trajectory
    start_qpos: tuple[float, float, float, float, float]  # agent xy, block xy, angle
    goal_qpos: tuple[float, float, float, float, float]
    final_qpos: tuple[float, float, float, float, float]
    success: bool  # the success test passed where an executed chunk ended (DINO-WM's MPC)
    success_any_step: bool  # ... at any env step (lenient; the trial went on after a mid-chunk pass)
    steps_to_success: int | None
    steps: int
    final_distance: float  # agent + block position error (one norm, table units)
    planning_time_s: float
    seed: int
    block_xy: list[tuple[float, float]]  # executed block path


@dataclass
class PushTSweepResults:
    method: str  # a row of hwm.pusht.report.ROW_NAMES (oracle: the simulator as world model; random: chance)
    planner: str  # cem
    d: int
    budget: dict[str, int]
    params: dict[str, Any]
    host: dict[str, Any]
    trials_key: str
    split: str  # "validation" or "test": the trials' half of the held-out episodes (hwm.analysis.selection)
    job_key: str
    max_steps: int
    eval_wall_s: float
    trials: list[PushTTrialRecord]

    def to_json(self) -> str:
        return json.dumps({"format": PUSHT_RESULTS_FORMAT, **asdict(self)}) + "\n"

    @classmethod
    def from_json(cls, text: str, source: str = "results.json") -> PushTSweepResults:
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"{source}: not JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
        if not isinstance(doc, dict) or doc.get("format") != PUSHT_RESULTS_FORMAT:
            found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
            raise ValueError(f"{source}: format {found!r}, expected {PUSHT_RESULTS_FORMAT!r}")
        try:  # the maze schema's field-by-field check (presence, JSON type, no unknown names)
            return check_record(cls, {k: v for k, v in doc.items() if k != "format"})
        except ValueError as e:
            raise ValueError(f"{source}: {e}") from None
