"""Stage `pusht_report`: the Push-T success table, Pareto plot at d = 50 and plan pictures from
the `pusht_sweep` (ceiling, chance) and `pusht_plan` (learned models) results, and the high level's
prediction error by horizon beside the low level's from `pusht_train_hwm`'s diagnostics
(hwm.pusht.report). Writes only into ctx.out."""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field

from stages.api import JobContext


@dataclass
class Params:
    profile: str = "?"  # the pipeline profile the results come from (shown in the title)
    # {stage: [matrix point]}: what was planned upstream, filled by `hwm report` (partial_inputs)
    expected_inputs: dict[str, list[dict]] = field(default_factory=dict)


def run(p: Params, ctx: JobContext) -> dict:
    from hwm.pusht.report import build_pusht_report
    from hwm.pusht.results import PushTSweepResults
    from stages.maze.report import git_commit

    results = [PushTSweepResults.from_json(a.file("results.json").read_text(), f"{stage} {a.key[:12]}")
               for stage in ("pusht_sweep", "pusht_plan") for a in ctx.inputs.get(stage, [])]
    if not results:
        raise ValueError("pusht_report has no pusht_sweep results; add pusht_sweep to its deps")
    provenance = {"commit": git_commit(), "report_key": ctx.key,
                  "built_utc": time.strftime("%Y-%m-%d %H:%M:%SZ", time.gmtime())}
    if p.expected_inputs:  # `hwm report` on a partial store: say how many planned points are not in yet
        planned = sum(len(p.expected_inputs.get(stage, [])) for stage in ("pusht_sweep", "pusht_plan"))
        provenance["missing points"] = f"{planned - len(results)} of {planned} planned (a partial run)"
    horizons = {}  # each training seed's high level vs its low level by horizon (hwm.pusht.training.highlevel_vs_lowlevel)
    for a in ctx.inputs.get("pusht_train_hwm", []):
        diag = json.loads(a.file("diagnostics.json").read_text()).get("vs_low_level")
        if diag:
            horizons[int(a.params.get("replicate", 0))] = diag
    summary = build_pusht_report(ctx.out, results, p.profile, provenance, horizons)
    return {"points": len(summary["points"])}
