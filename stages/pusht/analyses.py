"""Stage `pusht_analyses` (`make analyses`): Push-T's analyses — the macro-action dimension and
model size — from the main table's default rows and the analysis stages' variants
(hwm.pusht.analyses). Reads stored results only; writes into ctx.out."""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field

from hwm.pusht.analyses import AnalysisBudgets
from stages.api import JobContext

SOURCES = ("pusht_plan", "pusht_sweep", "pusht_analysis_plan_hl", "pusht_analysis_plan_size")


@dataclass
class Params:
    profile: str = "?"  # the pipeline profile the results come from (shown in the title)
    # the budget keys the analysis rows plan at: the main table's default rows are read at the same ones
    hierarchical_budget: dict = field(default_factory=lambda: dict(AnalysisBudgets().hierarchical))
    flat_budget: dict = field(default_factory=lambda: dict(AnalysisBudgets().flat))
    ds: list = field(default_factory=lambda: list(AnalysisBudgets().ds))  # the distances reported
    # {stage: [matrix point]}: what was planned upstream, filled by `hwm report` (partial_inputs)
    expected_inputs: dict[str, list[dict]] = field(default_factory=dict)


def _trainings(ctx: JobContext, stage: str, default: bool) -> list[dict]:
    return [{"params": dict(a.params), "default": default, "key": a.key,
             "diagnostics": json.loads(a.file("diagnostics.json").read_text())} for a in ctx.inputs.get(stage, [])]


def run(p: Params, ctx: JobContext) -> dict:
    from hwm.pusht.analyses import build_analyses
    from hwm.pusht.results import PushTSweepResults
    from stages.maze.report import git_commit

    results = [PushTSweepResults.from_json(a.file("results.json").read_text(), f"{stage} {a.key[:12]}")
               for stage in SOURCES for a in ctx.inputs.get(stage, [])]
    provenance = {"commit": git_commit(), "built_utc": time.strftime("%Y-%m-%d %H:%M:%SZ", time.gmtime())}
    hl = _trainings(ctx, "pusht_train_hwm", True) + _trainings(ctx, "pusht_analysis_train_hwm", False)
    ll = _trainings(ctx, "pusht_train_wm", True) + _trainings(ctx, "pusht_analysis_train_wm", False)
    summary = build_analyses(ctx.out, results, hl, ll, AnalysisBudgets(p.hierarchical_budget, p.flat_budget, tuple(p.ds)),
                             p.profile, provenance)
    return {"points": summary["points"]}
