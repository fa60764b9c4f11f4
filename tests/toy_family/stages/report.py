"""`toy_report`: a table with the chance row and the oracle configuration chosen on validation, with intervals."""
from __future__ import annotations

import json
from dataclasses import dataclass

from stages.api import JobContext

from tests.toy_family.stages.sweep import METHODS


@dataclass
class Params:
    title: str = "Toy family"


def run(p: Params, ctx: JobContext) -> dict:
    from hwm.analysis.selection import Reading, choose
    from hwm.analysis.stats import success_stats

    points = [json.loads(a.file("results.json").read_text()) for a in ctx.inputs["toy_sweep"]]
    read = Reading(split=lambda q: q["split"], config=lambda q: json.dumps(q["budget"], sort_keys=True),
                   rate=lambda q: sum(q["success"]) / len(q["success"]), time=lambda q: q["planning_time_s"])
    lines, rows = [f"# {p.title}", "", "| method | success | 95% CI |", "|---|---|---|"], {}
    for method in METHODS:
        mine = [q for q in points if q["method"] == method]
        best = choose([q for q in mine if q["split"] == "test"], [q for q in mine if q["split"] == "validation"],
                      read, method)
        s = success_stats(best["success"])
        rows[method] = {"rate": s.success_rate, "budget": best["budget"]}
        lines.append(f"| {method} | {s.successes}/{s.n} | [{100 * s.ci95[0]:.0f}, {100 * s.ci95[1]:.0f}] |")
    (ctx.out / "report.md").write_text("\n".join(lines) + "\n")
    return rows
