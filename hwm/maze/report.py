"""Build the Diverse Maze report: Markdown, self-contained HTML, summary.json, trials.csv, PNGs.

The data flow: ``artifacts`` reads the artifact directories into records, ``aggregate`` turns the
sweep records into evaluated points, ``sweep_sections`` and ``diagnostics_section`` write the
sections into a ``document.Doc``, and ``build_report`` writes it out with the tables. The builder
knows nothing of the store or the pipeline. Anything optional that is missing makes its section
say what is missing; the report never fails for a partial sweep.

Every number names where it came from: the table of evaluated points lists each point's sweep
artifact key, host, profile and trials key, and ``summary.json`` carries the same per point.
"""
from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from hwm.maze.aggregate import Point, best_point, evaluate_points, find_missing
from hwm.maze.artifacts import SweepRecord, TrainingRecord
from hwm.maze.diagnostics_section import diagnostics_section
from hwm.analysis.document import Doc
from hwm.analysis.labels import band_str, budget_label, ci_str, host_label, low_level_model, method_label, pct, time_str
from hwm.maze.sweep_sections import band_section, ladder, overview_section, per_layout_section

SUMMARY_FORMAT = "hwm-report-summary/1"


def build_report(
    out_dir: Path,
    sweeps: list[SweepRecord],
    trainings: dict[str, TrainingRecord | None] | None = None,
    layouts: dict[str, list[str]] | None = None,
    expected_points: list[dict] | None = None,
    provenance: dict[str, Any] | None = None,
    profile: str = "?",
    max_plan_panels: int = 3,
) -> dict[str, Any]:
    """Write report.md, report.html, summary.json, trials.csv and the PNGs into ``out_dir``.

    ``trainings`` maps "low" / "high" to the train_pldm / train_hwm records. ``provenance["trials"]``
    (optional) describes the trials artifacts (``trials_sources``): the opening paragraph says
    where the trials come from, hand-written ones by file. Returns a small summary (file names,
    point count, missing count) for the stage manifest.
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    trainings = trainings or {}
    provenance = dict(provenance or {})
    points, problems = evaluate_points(sweeps, profile)
    missing, missing_source = find_missing(expected_points, points)
    bands = sorted({p.band for p in points} | {tuple(m["band"]) for m in missing})
    commit = provenance.get("commit", "unknown")
    low = trainings.get("low")
    low_model = low_level_model(low.diagnostics if low else None)

    doc = Doc()
    doc.h(1, "Diverse Maze: flat vs hierarchical planning")
    doc.p(f"Profile `{profile}` · commit `{commit}` · built {provenance.get('built_utc', '?')} · "
          f"{len(points)} evaluated sweep points, {len(missing)} missing. Success rates carry 95% "
          "Clopper–Pearson intervals; columns labelled *paper's* are the paper's Table tab:maze "
          "(GPU, its own budgets and 20 held-out layouts), not ours. " + trials_sentence(points, provenance))
    overview_section(doc, points, bands, low_model)
    for band in bands:
        band_section(doc, out_dir, band, [p for p in points if p.band == band], layouts, commit, profile,
                     max_plan_panels, low_model)
    per_layout_section(doc, points, bands)
    diagnostics_section(doc, out_dir, trainings, commit, profile)
    _points_section(doc, points, missing, missing_source, problems)
    _provenance_section(doc, provenance)  # below the results: a reader comes for those first

    (out_dir / "report.md").write_text(doc.markdown())
    (out_dir / "report.html").write_text(doc.html(out_dir, f"hwm report ({profile})"))
    _write_trials_csv(out_dir / "trials.csv", points)
    files = sorted(p.name for p in out_dir.iterdir() if p.is_file() and p.name != "summary.json") + ["summary.json"]
    summary = {
        "format": SUMMARY_FORMAT,
        "provenance": {**provenance, "profile": profile},
        "points": [_point_summary(p) for p in points],
        "best": [{"band": list(b), "method": m, "artifact": bp.artifact, "success_rate": _num(bp.success_rate)}
                 for b in bands for m in ladder(points)
                 if (bp := best_point([p for p in points if p.band == b and p.method == m]))],
        "missing_points": missing,
        "missing_points_source": missing_source,
        "unusable_artifacts": problems,
        "files": files,
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1, sort_keys=True))
    return {"points": len(points), "missing": len(missing), "files": files,
            "build_s": round(time.perf_counter() - t0, 2)}


def _provenance_section(doc: Doc, provenance: dict[str, Any]) -> None:
    doc.h(2, "Provenance")
    items = [f"commit: `{provenance.get('commit', 'unknown')}`"]
    if provenance.get("report_key"):
        items.append(f"report job key: `{provenance['report_key']}`")
    for stage, keys in sorted((provenance.get("inputs") or {}).items()):
        shown = ", ".join(f"`{k[:12]}`" for k in keys[:8]) + (f" … ({len(keys)} in all)" if len(keys) > 8 else "")
        items.append(f"input `{stage}`: {shown}")
    if provenance.get("report_host"):
        items.append(f"report built on: {provenance['report_host']}")
    items += [f"trials `{t['key'][:12]}` ({t['stage']}, {t.get('split', '?')} split): {_trials_origin(t)}"
              for t in provenance.get("trials") or []]
    doc.items(items)
    doc.p("Artifact keys are abbreviated to 12 hex digits here; `summary.json` and `trials.csv` hold them in full.")


def trials_sentence(points: list[Point], provenance: dict[str, Any]) -> str:
    """Where the trials of the points come from, one clause per split: hand-written ones by file."""
    known = {t["key"]: t for t in provenance.get("trials") or []}
    clauses = []
    for split in ("test", "validation"):
        keys = sorted({p.trials_ref for p in points if p.split == split})
        if keys:
            origins = "; ".join(_trials_origin(known[k]) if k in known else f"trials artifact `{k[:12]}`" for k in keys)
            clauses.append(f"{split} trials: {origins}")
    return ("Trials: " + "; ".join(clauses) + ".") if clauses else ""


def _trials_origin(t: dict[str, Any]) -> str:
    if t.get("source") == "file":
        name = f"`{t['file']}`" if t.get("file") else "a file"
        sha = f" (sha256 `{t['file_sha256'][:12]}`)" if t.get("file_sha256") else ""
        return f"**hand-written**, from {name}{sha} (`hwm run --set trials.file=…`, e.g. `make handwritten`)"
    if t.get("source"):
        return f"sampled from the probe episodes (stage `{t['source']}`) by `{t['stage']}`"
    return f"trials artifact `{t['key'][:12]}` (origin not recorded)"


def _point_summary(p: Point) -> dict[str, Any]:
    """The per-point record of summary.json (the issue's 11 fields + the artifact key)."""
    return {
        "method": p.method,
        "band": list(p.band),
        "budget": p.budget,
        "n": p.n,
        "successes": p.successes,
        "success_rate": _num(p.success_rate),
        "ci95": [round(p.ci95[0], 6), round(p.ci95[1], 6)],
        "planning_time_s_mean": _num(p.planning_time_s_mean),
        "host": host_label(p.host, with_hostname=True),
        "trials": p.trials_ref,
        "split": p.split,
        "profile": p.profile,
        "artifact": p.artifact,
    }


def _num(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), 6)


def _points_section(doc: Doc, points: list[Point], missing: list[dict], missing_source: str,
                    problems: list[dict]) -> None:
    doc.h(2, "All evaluated points")
    doc.table(["band", "method", "trials", "budget", "n", "successes", "success %", "95% CI %", "mean plan time [s]",
               "host", "profile", "trials artifact", "sweep artifact"],
              [[band_str(p.band), method_label(p.method), p.split, budget_label(p.budget), p.n, p.successes, pct(p.success_rate),
                ci_str(p.ci95), time_str(p.planning_time_s_mean), host_label(p.host, with_hostname=True),
                p.profile, f"`{p.trials_ref[:12]}`", f"`{p.artifact[:12]}`"] for p in points])
    doc.h(2, "Missing sweep points")
    doc.p(f"Expected points: {missing_source}.")
    if missing:
        doc.table(["band", "method", "budget"],
                  [[band_str(tuple(m["band"])), method_label(m["method"]), budget_label(m["budget"])] for m in missing])
    else:
        doc.p("None: every expected point was evaluated.")
    if problems:
        doc.h(3, "Sweep artifacts that could not be used")
        doc.table(["artifact", "params", "problem"],
                  [[f"`{q['artifact'][:12]}`", json.dumps(q["params"], sort_keys=True), q["problem"]] for q in problems])


TRIAL_COLUMNS = ["artifact", "method", "split", "band_lo", "band_hi", "budget", "profile", "host", "trials", "trial",
                 "layout", "trial_band_lo", "trial_band_hi", "start_row", "start_col", "goal_row", "goal_col",
                 "success", "steps", "final_distance", "planning_time_s", "n_replans", "replan_time_s_mean"]


def _write_trials_csv(path: Path, points: list[Point]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(TRIAL_COLUMNS)
        for p in points:
            for t in p.trials:
                w.writerow([p.artifact, p.method, p.split, p.band[0], p.band[1], json.dumps(p.budget, sort_keys=True),
                            p.profile, host_label(p.host, with_hostname=True), p.trials_ref, t.trial, t.layout,
                            *t.band, *t.start, *t.goal, int(t.success), t.steps, t.final_distance,
                            t.planning_time_s, len(t.replan_times_s),
                            f"{np.mean(t.replan_times_s):.6g}" if t.replan_times_s else ""])
