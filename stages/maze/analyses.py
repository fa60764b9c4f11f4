"""Stage `maze_analyses` (`make analyses`): the paper's §5 analyses on the maze, a report built from
the main sweep's default rows and the analysis stages' variants (hwm.maze.analyses). Reads stored
results only; writes into ctx.out."""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field

from hwm.maze.analyses import AnalysisBudgets
from stages.api import JobContext


@dataclass
class Params:
    profile: str = "?"  # the pipeline profile the results come from (shown in the title)
    # the budgets the analysis rows plan at: the main sweep's default rows are read at the same ones
    hierarchical_budget: dict = field(default_factory=lambda: dict(AnalysisBudgets().hierarchical))
    flat_budget: dict = field(default_factory=lambda: dict(AnalysisBudgets().flat))
    bands: list = field(default_factory=lambda: [list(b) for b in AnalysisBudgets().bands])  # the bands reported
    # {stage: [matrix point]}: what was planned upstream, filled by `hwm report` (partial_inputs)
    expected_inputs: dict[str, list[dict]] = field(default_factory=dict)


def _trainings(ctx: JobContext, stage: str, default: bool) -> list[dict]:
    return [{"params": dict(a.params), "default": default, "key": a.key,
             "diagnostics": json.loads(a.file("diagnostics.json").read_text())} for a in ctx.inputs.get(stage, [])]


def run(p: Params, ctx: JobContext) -> dict:
    from hwm.maze.analyses import build_analyses
    from hwm.maze.results import SweepResults
    from stages.maze.report import git_commit

    results = [SweepResults.from_json(a.file("results.json").read_text(), f"{stage} {a.key[:12]}")
               for stage in ("sweep", "analysis_sweep_hl", "analysis_sweep_size") for a in ctx.inputs.get(stage, [])]
    provenance = {"commit": git_commit(), "built_utc": time.strftime("%Y-%m-%d %H:%M:%SZ", time.gmtime())}
    hl = _trainings(ctx, "train_hwm", True) + _trainings(ctx, "analysis_train_hwm", False)
    ll = _trainings(ctx, "train_pldm", True) + _trainings(ctx, "analysis_train_pldm", False)
    summary = build_analyses(ctx.out, results, hl, ll, AnalysisBudgets(p.hierarchical_budget, p.flat_budget,
                                                                     tuple(tuple(b) for b in p.bands)),
                             p.profile, provenance)
    return {"points": summary["points"]}
