"""Report stage: gather the sweep, training and layouts artifacts and build the report.

Writes report.md, report.html (self-contained), summary.json, trials.csv and PNGs into
``ctx.out`` (the artifact; the CLI copies it to the stage's ``publish`` directory, ``reports/``).
It only reads stored results, so ``make report`` rebuilds it offline without recomputing.
"""
from __future__ import annotations

import hashlib
import json
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

from stages.api import InputArtifact, JobContext
from stages.host import cpu_name

REPO_ROOT = Path(__file__).resolve().parents[2]  # stages/maze/report.py -> the checkout
TRIALS_DIR = REPO_ROOT / "docs" / "trials"  # where the project keeps hand-written trials files


@dataclass
class Params:
    profile: str = "?"  # the pipeline profile the results come from (shown on every number)
    # {stage: [matrix point]}: what was planned upstream, filled by `hwm report` (partial_inputs)
    expected_inputs: dict[str, list[dict]] = field(default_factory=dict)
    max_plan_panels: int = 3  # trials drawn per band in the plan pictures


def git_commit() -> str:
    """HEAD, with "+dirty" when the tree has changes; "unknown" outside a git checkout."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, timeout=10)
        return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def trials_source(art: InputArtifact) -> dict:
    """Where a trials artifact's trials come from: its trials.json meta (source: "file" for a
    hand-written file, else the probe stage sampled) and, for a file, its content hash (the trials
    job's `file` param, "sha256:..."; the path never enters a key) and the file of docs/trials/
    with that content, if any."""
    try:
        meta = json.loads(art.file("trials.json").read_text()).get("meta") or {}
    except (OSError, ValueError):
        meta = {}
    out = {"key": art.key, "stage": art.stage, "source": meta.get("source") or art.summary.get("source"),
           "split": meta.get("split") or art.params.get("split")}
    file_param = str(art.params.get("file") or "")
    if file_param.startswith("sha256:"):
        out["file_sha256"] = sha = file_param.split(":", 1)[1]
        named = [f for f in sorted(TRIALS_DIR.glob("*.json")) if hashlib.sha256(f.read_bytes()).hexdigest() == sha]
        if named:
            out["file"] = named[0].relative_to(REPO_ROOT).as_posix()
    return out


def run(p: Params, ctx: JobContext) -> dict | None:
    import socket

    from hwm.maze import artifacts, report

    sweeps = [artifacts.load_sweep_dir(a.path, a.key, a.params) for a in ctx.inputs.get("sweep", [])]
    trainings = {}
    for level, stage in (("low", "train_pldm"), ("high", "train_hwm")):
        arts = ctx.inputs.get(stage) or []
        trainings[level] = artifacts.load_training_dir(arts[0].path, arts[0].key) if arts else None
    layout_arts = ctx.inputs.get("layouts") or []
    layouts = artifacts.load_layouts_file(layout_arts[0].path / "layouts.json") if layout_arts else None
    if layout_arts and layouts is None:
        ctx.log.warning("layouts artifact %s has no readable layouts.json; plans drawn without walls",
                        layout_arts[0].key[:12])

    provenance = {
        "commit": git_commit(),
        "report_key": ctx.key,
        "built_utc": time.strftime("%Y-%m-%d %H:%M:%SZ", time.gmtime()),
        "report_host": f"{cpu_name()} on {socket.gethostname()}",
        "inputs": {stage: [a.key for a in arts] for stage, arts in sorted(ctx.inputs.items())},
        "trials": [trials_source(a) for stage in ("trials", "trials_val") for a in ctx.inputs.get(stage, [])],
    }
    ctx.progress(0.1, f"building report from {len(sweeps)} sweep artifacts")
    # `hwm report` on a partial store lists the planned points; a full run hands over every one
    expected = p.expected_inputs.get("sweep", []) if p.expected_inputs else None
    summary = report.build_report(ctx.out, sweeps, trainings, layouts, expected_points=expected,
                                  provenance=provenance, profile=p.profile, max_plan_panels=p.max_plan_panels)
    ctx.progress(1.0, f"report: {summary['points']} points, {summary['missing']} missing")
    return {"points": summary["points"], "missing": summary["missing"], "build_s": summary["build_s"]}
