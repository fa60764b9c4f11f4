"""Stage `franka_report`: the Franka success tables (per task family, per configuration) beside
the paper's §4.1 from the `franka_sweep` and `franka_plan` results (hwm.franka.report). Writes only into ctx.out."""
from __future__ import annotations

import time
from dataclasses import dataclass, field

from stages.api import JobContext

SOURCES = ("franka_sweep", "franka_plan")


@dataclass
class Params:
    profile: str = "?"  # the pipeline profile the results come from (shown in the title)
    # {stage: [matrix point]}: what was planned upstream, filled by `hwm report` (partial_inputs)
    expected_inputs: dict[str, list[dict]] = field(default_factory=dict)


def run(p: Params, ctx: JobContext) -> dict:
    import json

    from hwm.franka.planning import RESULTS_FORMAT
    from hwm.franka.report import build_franka_report
    from stages.maze.report import git_commit

    docs = []
    for stage in SOURCES:
        for a in ctx.inputs.get(stage, []):
            d = json.loads(a.file("results.json").read_text())
            if d.get("format") != RESULTS_FORMAT:
                raise ValueError(f"{stage} {a.key[:12]}: results format {d.get('format')!r}, expected {RESULTS_FORMAT!r}")
            docs.append(d)
    if not docs:
        raise ValueError("franka_report has no franka_sweep results; add franka_sweep to its deps")
    provenance = {"commit": git_commit(), "report_key": ctx.key,
                  "built_utc": time.strftime("%Y-%m-%d %H:%M:%SZ", time.gmtime())}
    if p.expected_inputs:
        planned = sum(len(p.expected_inputs.get(stage, [])) for stage in SOURCES)
        provenance["missing points"] = f"{planned - len(docs)} of {planned} planned (a partial run)"
    trials = None
    if ctx.inputs.get("franka_trials"):  # the test trials: the picture of where each row left the cube
        from hwm.franka.tasks import load_trials

        trials = load_trials(ctx.one("franka_trials").file("trials.json"))[0]
    aligned = None
    if ctx.inputs.get("franka_alignment"):
        from hwm.franka.alignment import ALIGNMENT_FORMAT

        a = json.loads(ctx.one("franka_alignment").file("alignment.json").read_text())
        if a.get("format") != ALIGNMENT_FORMAT:
            raise ValueError(f"franka_alignment: format {a.get('format')!r}, expected {ALIGNMENT_FORMAT!r}")
        aligned = a["summary"]
    encoder = (json.loads(ctx.one("franka_train_wm").file("diagnostics.json").read_text())
               if ctx.inputs.get("franka_train_wm") else None)
    summary = build_franka_report(ctx.out, docs, p.profile, provenance, trials, aligned, encoder)
    return {"points": len(summary["points"])}
