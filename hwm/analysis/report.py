"""Build the Diverse Maze report from plain records: Markdown, self-contained HTML, JSON, CSV, PNGs.

Inputs are plain Python data (what ``results.json``, ``metrics.npz``, ``diagnostics.json`` and
``layouts.json`` hold) so the builder knows nothing of the store or the pipeline; the loaders at
the bottom read those files from artifact directories. Anything optional that is missing makes
its section say what is missing; the report never fails for a partial sweep.

Every number names where it came from: the table of evaluated points lists each point's sweep
artifact key, host, profile and trials digest, and ``summary.json`` carries the same per point.
"""
from __future__ import annotations

import base64
import csv
import html
import json
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from hwm.analysis import plots
from hwm.analysis.results import SweepResults, TrialRecord
from hwm.analysis.stats import clopper_pearson, pareto_frontier

SUMMARY_FORMAT = "hwm-report-summary/1"

# The paper's Table "Diverse Maze Across Task Horizons" (tab:maze): success rates on 20 held-out
# layouts, each method at its chosen budget, on GPU hardware.
PAPER_MAZE_SUCCESS = {
    "flat": {(5, 8): 1.00, (9, 12): 0.84, (13, 16): 0.44},
    "hierarchical": {(5, 8): 1.00, (9, 12): 0.95, (13, 16): 0.83},
}
PAPER_MAZE_BASELINES = {  # policy baselines of the same table, for context only
    "GCIQL": {(5, 8): 0.85, (9, 12): 0.40, (13, 16): 0.33},
    "HIQL": {(5, 8): 0.88, (9, 12): 0.73, (13, 16): 0.48},
    "HILP": {(5, 8): 0.48, (9, 12): 0.20, (13, 16): 0.10},
}
METHODS = ("flat", "hierarchical")
# every row of the ladder the overview shows, bottom (chance) to top (ceilings); see hwm.planners.oracles
LADDER = ("random", "flat", "hierarchical", "bfs", "oracle")
LADDER_LABELS = {
    "random": "chance: MPPI with a goal-blind cost",
    "flat": "flat (learned model)",
    "hierarchical": "hierarchical (learned models)",
    "bfs": "BFS-path subgoals → learned low level (manual subgoals, §5.1)",
    "oracle": "ceiling: the simulator as world model, Euclidean cost (flat)",
}
SHARES = (("flat", "oracle"), ("hierarchical", "bfs"), ("hierarchical", "oracle"))  # learned / its ceiling
SUCCESS_RADIUS_CELLS = 0.5  # success: ‖xy − goal‖ < 0.5 (maze_size_scaling = 1, so cells)


# -- records ---------------------------------------------------------------------------------
@dataclass
class SweepRecord:
    """One sweep artifact: its key, the job's params, and its results.json (or why not)."""

    key: str
    params: dict[str, Any] = field(default_factory=dict)
    results: SweepResults | None = None
    error: str | None = None  # why results are missing / unreadable


@dataclass
class TrainingRecord:
    """One training artifact (low level: train_pldm, high level: train_hwm)."""

    key: str
    metrics: dict[str, np.ndarray] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)  # files that were absent or unreadable


@dataclass
class Point:
    """One evaluated sweep point (method × band × budget) with its success statistics."""

    method: str
    band: tuple[int, int]
    budget: dict[str, Any]
    n: int
    successes: int
    success_rate: float
    ci95: tuple[float, float]
    planning_time_s_mean: float
    host: dict[str, Any]
    trials_ref: str  # the trials artifact key
    profile: str
    artifact: str  # the sweep artifact key
    trials: list[TrialRecord]

    @property
    def host_class(self) -> tuple:
        """Times are comparable only within one CPU model, thread count and device (and GPU model)."""
        return tuple(str(self.host.get(k, "?")) for k in ("cpu", "threads", "device", "gpu"))

    def summary(self) -> dict[str, Any]:
        """The per-point record of summary.json (the issue's 11 fields + the artifact key)."""
        return {
            "method": self.method,
            "band": list(self.band),
            "budget": self.budget,
            "n": self.n,
            "successes": self.successes,
            "success_rate": _num(self.success_rate),
            "ci95": [round(self.ci95[0], 6), round(self.ci95[1], 6)],
            "planning_time_s_mean": _num(self.planning_time_s_mean),
            "host": host_label(self.host, with_hostname=True),
            "trials": self.trials_ref,
            "profile": self.profile,
            "artifact": self.artifact,
        }


def _num(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), 6)


def host_label(host: dict[str, Any], with_hostname: bool = False) -> str:
    gpu = f", {host['gpu']}" if host.get("gpu") else ""
    s = f"{host.get('cpu', 'unknown CPU')} ({host.get('threads', '?')} threads, {host.get('device', '?')}{gpu})"
    if with_hostname and host.get("hostname"):
        s += f" on {host['hostname']}"
    return s


def budget_label(budget: dict[str, Any], keys: Iterable[str] | None = None) -> str:
    keys = sorted(budget) if keys is None else [k for k in sorted(budget) if k in set(keys)]
    return ", ".join(f"{k}={budget[k]}" for k in keys) or "default"


def _short_budget(budget: dict[str, Any], keys: Iterable[str]) -> str:
    """Compact label for plot annotations: only the keys that vary, abbreviated (hl_samples → hs)."""
    abbr = lambda k: "".join(w[0] for w in k.split("_") if w)  # noqa: E731
    return " ".join(f"{abbr(k)}{budget[k]}" for k in sorted(budget) if k in set(keys))


def _band(x: Any) -> tuple[int, int]:
    lo, hi = x
    return int(lo), int(hi)


def _band_str(band: tuple[int, int]) -> str:
    return f"[{band[0]},{band[1]}]"


def _band_file(band: tuple[int, int]) -> str:
    return f"{band[0]}-{band[1]}"


def _pct(x: float | None, digits: int = 1) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{100 * x:.{digits}f}"


def _ci_str(ci: tuple[float, float]) -> str:
    return f"[{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"


def _time_str(t: float) -> str:
    return "–" if t is None or not math.isfinite(t) else f"{t:.3g}"


# -- points ----------------------------------------------------------------------------------
def evaluate_points(sweeps: list[SweepRecord], profile: str = "?") -> tuple[list[Point], list[dict]]:
    """Success statistics per sweep artifact; returns (points, problems) with one problem per
    artifact whose results could not be used."""
    points, problems = [], []
    for rec in sweeps:
        res = rec.results
        if res is None:
            problems.append({"artifact": rec.key, "params": rec.params, "problem": rec.error or "no results.json"})
            continue
        k = sum(t.success for t in res.trials)
        n = len(res.trials)
        points.append(Point(
            method=method_name(res.method, res.planner), band=res.band, budget=dict(res.budget),
            n=n, successes=k, success_rate=k / n if n else float("nan"), ci95=clopper_pearson(k, n),
            planning_time_s_mean=float(np.mean([t.planning_time_s for t in res.trials])) if n else float("nan"),
            host=res.host, trials_ref=res.trials_key, profile=profile, artifact=rec.key, trials=res.trials,
        ))
        if n == 0:
            problems.append({"artifact": rec.key, "params": rec.params, "problem": "results.json has no trials"})
    points.sort(key=lambda p: (p.band, p.method, _budget_sort_key(p.budget)))
    return points, problems


def _budget_sort_key(budget: dict[str, Any]) -> tuple:
    """Numeric order within a method (samples 70 < 250 < 1000), whatever the value types."""
    return tuple((k, budget[k] if _is_number(budget[k]) else math.inf, str(budget[k])) for k in sorted(budget))


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _budget_matches(expected: dict[str, Any], actual: dict[str, Any]) -> bool:
    """An expected budget names the swept keys; the stored budget may hold more (resolved defaults)."""
    return all(k in actual and actual[k] == v for k, v in expected.items())


def method_name(method: str, planner: str | None) -> str:
    """A sweep point's method as the report groups it: MPPI (the maze default) keeps the bare
    name, another sampler is its own method with its own rows and curve (e.g. "flat/cem")."""
    return method if planner in (None, "mppi") else f"{method}/{planner}"


def find_missing(expected: list[dict] | None, points: list[Point]) -> tuple[list[dict], str]:
    """Expected sweep points with no evaluated point, and where the expected list came from.

    Without an explicit list, the expected grid is inferred: every method at every band seen,
    with each budget that method was seen with.
    """
    source = "given by the pipeline (expected_points)"
    if not expected:
        source = "inferred (every method × every band seen × that method's budgets seen)"
        bands = sorted({p.band for p in points})
        budgets: dict[str, list[dict]] = {}
        for p in points:
            if p.budget not in budgets.setdefault(p.method, []):
                budgets[p.method].append(p.budget)
        expected = [{"method": m, "band": list(b), "budget": bud} for m in budgets for b in bands for bud in budgets[m]]
    missing = []
    for e in expected:
        band = _band(e["band"])
        method = method_name(e["method"], e.get("planner"))
        if not any(p.method == method and p.band == band and _budget_matches(e.get("budget") or {}, p.budget)
                   for p in points):
            missing.append({"method": method, "band": list(band), "budget": e.get("budget") or {}})
    return missing, source


def best_point(points: list[Point]) -> Point | None:
    """Highest success rate; ties go to the faster point, then to the larger n."""
    pts = [p for p in points if p.n > 0]
    if not pts:
        return None
    return max(pts, key=lambda p: (p.success_rate, -_finite_or_inf(p.planning_time_s_mean), p.n))


def _finite_or_inf(t: float) -> float:
    return t if math.isfinite(t) else float("inf")


def best_within_time(points: list[Point], time_limit: float) -> Point | None:
    """The best point whose mean planning time does not exceed ``time_limit`` (same host class)."""
    return best_point([p for p in points if math.isfinite(p.planning_time_s_mean) and p.planning_time_s_mean <= time_limit])


# -- document blocks (rendered to Markdown and to HTML) -------------------------------------
class Doc:
    def __init__(self) -> None:
        self.blocks: list[tuple] = []

    def h(self, level: int, text: str) -> None:
        self.blocks.append(("h", level, text))

    def p(self, text: str) -> None:
        self.blocks.append(("p", text))

    def items(self, items: list[str]) -> None:
        if items:
            self.blocks.append(("list", items))

    def table(self, header: list[str], rows: list[list[Any]]) -> None:
        self.blocks.append(("table", header, [[str(c) for c in r] for r in rows]))

    def img(self, name: str, alt: str) -> None:
        self.blocks.append(("img", name, alt))

    def markdown(self) -> str:
        out = []
        for b in self.blocks:
            if b[0] == "h":
                out.append("#" * b[1] + " " + b[2])
            elif b[0] == "p":
                out.append(b[1])
            elif b[0] == "list":
                out.append("\n".join(f"- {it}" for it in b[1]))
            elif b[0] == "table":
                esc = lambda c: c.replace("|", "\\|")  # noqa: E731
                lines = ["| " + " | ".join(esc(c) for c in b[1]) + " |", "|" + "---|" * len(b[1])]
                lines += ["| " + " | ".join(esc(c) for c in r) + " |" for r in b[2]]
                out.append("\n".join(lines))
            elif b[0] == "img":
                out.append(f"![{b[2]}]({b[1]})")
        return "\n\n".join(out) + "\n"

    def html(self, out_dir: Path, title: str) -> str:
        """A single self-contained page: images are embedded as base64 data URIs."""
        body = []
        for b in self.blocks:
            if b[0] == "h":
                body.append(f"<h{b[1]}>{_inline(b[2])}</h{b[1]}>")
            elif b[0] == "p":
                body.append(f"<p>{_inline(b[1])}</p>")
            elif b[0] == "list":
                body.append("<ul>" + "".join(f"<li>{_inline(it)}</li>" for it in b[1]) + "</ul>")
            elif b[0] == "table":
                head = "".join(f"<th>{_inline(c)}</th>" for c in b[1])
                rows = "".join("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>" for r in b[2])
                body.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
            elif b[0] == "img":
                data = base64.b64encode((out_dir / b[1]).read_bytes()).decode()
                body.append(f'<figure><img src="data:image/png;base64,{data}" alt="{html.escape(b[2])}">'
                            f"<figcaption>{_inline(b[2])}</figcaption></figure>")
        style = ("body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}"
                 "table{border-collapse:collapse;margin:1em 0;font-size:0.9em}"
                 "td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}th{background:#f0f0f0}"
                 "img{max-width:100%}figure{margin:1em 0}figcaption{font-size:0.85em;color:#555}"
                 "code{background:#f4f4f4;padding:0 3px;font-size:0.9em}")
        return (f"<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>{html.escape(title)}</title>"
                f"<style>{style}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n")


def _inline(text: str) -> str:
    """Escape, then render the inline Markdown the report uses: `code`, **bold**, *italic*."""
    s = html.escape(text)
    s = re.sub(r"`([^`]+)`", r"<code>\1</code>", s)
    s = re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", s)
    return re.sub(r"\*([^*\s][^*]*)\*", r"<i>\1</i>", s)


# -- the report ------------------------------------------------------------------------------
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

    ``trainings`` maps "low" / "high" to the train_pldm / train_hwm records. Returns a small
    summary (file names, point count, missing count) for the stage manifest.
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    trainings = trainings or {}
    provenance = dict(provenance or {})
    points, problems = evaluate_points(sweeps, profile)
    missing, missing_source = find_missing(expected_points, points)
    bands = sorted({p.band for p in points} | {_band(m["band"]) for m in missing})
    commit = provenance.get("commit", "unknown")

    doc = Doc()
    doc.h(1, "Diverse Maze: flat vs hierarchical planning")
    doc.p(f"Profile `{profile}` · commit `{commit}` · built {provenance.get('built_utc', '?')} · "
          f"{len(points)} evaluated sweep points, {len(missing)} missing. Success rates carry 95% "
          "Clopper–Pearson intervals; columns labelled *paper's* are the paper's Table tab:maze "
          "(GPU, its own budgets and 20 held-out layouts), not ours.")
    _provenance_section(doc, provenance)
    _overview_table(doc, points, bands)
    for band in bands:
        _band_section(doc, out_dir, band, [p for p in points if p.band == band], layouts, commit, profile,
                      max_plan_panels)
    _per_layout_section(doc, points, bands)
    _diagnostics_section(doc, out_dir, trainings, commit, profile)
    _points_section(doc, points, missing, missing_source, problems)

    (out_dir / "report.md").write_text(doc.markdown())
    (out_dir / "report.html").write_text(doc.html(out_dir, f"hwm report ({profile})"))
    _write_trials_csv(out_dir / "trials.csv", points)
    files = sorted(p.name for p in out_dir.iterdir() if p.is_file() and p.name != "summary.json") + ["summary.json"]
    summary = {
        "format": SUMMARY_FORMAT,
        "provenance": {**provenance, "profile": profile},
        "points": [p.summary() for p in points],
        "best": [{"band": list(b), "method": m, "artifact": bp.artifact, "success_rate": _num(bp.success_rate)}
                 for b in bands for m in METHODS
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
    doc.items(items)
    doc.p("Artifact keys are abbreviated to 12 hex digits here; `summary.json` and `trials.csv` hold them in full.")


def _overview_table(doc: Doc, points: list[Point], bands: list[tuple[int, int]]) -> None:
    doc.h(2, "Success rate per band (best budget of each method)")
    header = ["method"]
    for b in bands:
        header += [f"D∈{_band_str(b)} ours % [95% CI] (n)", f"D∈{_band_str(b)} paper's %"]
    rows = []
    best = {(m, b): best_point([p for p in points if p.band == b and p.method == m]) for m in LADDER for b in bands}
    for m in LADDER:
        if m not in METHODS and not any(best[m, b] for b in bands):
            continue
        row = [LADDER_LABELS[m]]
        for b in bands:
            bp = best[m, b]
            row.append(f"{_pct(bp.success_rate)} {_ci_str(bp.ci95)} ({bp.n})" if bp else "not evaluated")
            row.append(_paper_pct(m, b))
        rows.append(row)
    for learned, ceiling in SHARES:
        if any(best[learned, b] and best[ceiling, b] for b in bands):
            row = [f"share of the ceiling: {learned} / {ceiling}"]
            for b in bands:
                lo, hi = best[learned, b], best[ceiling, b]
                row += [f"{100 * lo.success_rate / hi.success_rate:.0f}%" if lo and hi and hi.success_rate else "–", ""]
            rows.append(row)
    for name, vals in PAPER_MAZE_BASELINES.items():
        row = [f"{name} (paper's, policy baseline)"]
        for b in bands:
            row += ["–", f"{100 * vals[b]:.0f}" if b in vals else "n/a"]
        rows.append(row)
    doc.table(header, rows)
    doc.p("\"n/a\" in a paper's column: the paper has no such band (a CPU profile may use shorter bands). "
          "Chance and the ceilings are measured on the same trials as the learned rows; a learned row reads "
          "against them, not against 0 and 100.")


def _paper_pct(method: str, band: tuple[int, int]) -> str:
    v = PAPER_MAZE_SUCCESS.get(method, {}).get(band)
    return "n/a" if v is None else f"{100 * v:.0f}"


def _band_section(doc: Doc, out_dir: Path, band: tuple[int, int], points: list[Point],
                  layouts: dict[str, list[str]] | None, commit: str, profile: str, max_plan_panels: int) -> None:
    doc.h(2, f"Band D∈{_band_str(band)}")
    by_method = {m: [p for p in points if p.method == m] for m in LADDER}
    best = {m: best_point(by_method[m]) for m in LADDER}

    doc.h(3, "Best budget of each method")
    rows = []
    for m in LADDER:
        bp = best[m]
        if bp is None and m not in METHODS:
            continue
        if bp is None:
            rows.append([m, "not evaluated", "", "", "", "", "", _paper_pct(m, band), ""])
            continue
        rows.append([m, budget_label(bp.budget), bp.n, bp.successes, _pct(bp.success_rate), _ci_str(bp.ci95),
                     _time_str(bp.planning_time_s_mean), _paper_pct(m, band), f"`{bp.artifact[:12]}`"])
    if best["flat"] and best["hierarchical"]:
        ours = 100 * (best["hierarchical"].success_rate - best["flat"].success_rate)
        paper = [PAPER_MAZE_SUCCESS[m].get(band) for m in ("hierarchical", "flat")]
        paper_d = "n/a" if None in paper else f"{100 * (paper[0] - paper[1]):+.0f}"
        rows.append(["hierarchical − flat", "", "", "", f"{ours:+.1f}", "", "", paper_d, ""])
    doc.table(["method", "budget", "n", "successes", "success %", "95% CI %", "mean plan time / episode [s]",
               "paper's success %", "sweep artifact"], rows)
    doc.p("The best of several budgets is picked on the same trials it is scored on, so it is optimistic "
          "by up to the width of its interval; the Pareto plot below shows every budget.")

    doc.h(3, "Matched budget")
    same = [(f, h) for f in by_method["flat"] for h in by_method["hierarchical"] if f.budget == h.budget]
    rows = []
    for f, h in same:
        rows.append([f"same budget: {budget_label(f.budget)}", _cell(f), _cell(h),
                     f"{100 * (h.success_rate - f.success_rate):+.1f}"])
    if best["hierarchical"] and by_method["flat"]:
        h = best["hierarchical"]
        same_host = [p for p in by_method["flat"] if p.host_class == h.host_class]
        f = best_within_time(same_host, h.planning_time_s_mean)
        rows.append([f"flat within hierarchical best's time (≤ {_time_str(h.planning_time_s_mean)} s, same host class)",
                     _cell(f) if f else "no flat point that fast", _cell(h),
                     f"{100 * (h.success_rate - f.success_rate):+.1f}" if f else "–"])
    if best["flat"] and by_method["hierarchical"]:
        f = best["flat"]
        same_host = [p for p in by_method["hierarchical"] if p.host_class == f.host_class]
        h = best_within_time(same_host, f.planning_time_s_mean)
        rows.append([f"hierarchical within flat best's time (≤ {_time_str(f.planning_time_s_mean)} s, same host class)",
                     _cell(f), _cell(h) if h else "no hierarchical point that fast",
                     f"{100 * (h.success_rate - f.success_rate):+.1f}" if h else "–"])
    if rows:
        doc.table(["comparison", "flat % [CI] (n) time", "hierarchical % [CI] (n) time", "Δ points"], rows)
    else:
        doc.p("Both methods are needed for a matched comparison; at least one was not evaluated in this band.")
    if by_method["flat"] and by_method["hierarchical"] and not same:
        doc.p("No budget was run by both methods (their budgets have different keys), so budgets are matched "
              "by planning time on the same host class.")

    doc.h(3, "Success vs planning time (Pareto)")
    timed = [p for p in points if math.isfinite(p.planning_time_s_mean)]
    classes = sorted({p.host_class for p in timed}, key=lambda c: -sum(p.host_class == c for p in timed))
    if not timed:
        doc.p("No planning times recorded in this band: no Pareto plot.")
    elif len(classes) > 1:
        doc.p(f"Points come from {len(classes)} host classes (CPU model, threads, device); planning times are "
              "only comparable within one, so there is one plot per host class.")
    for i, hc in enumerate(classes):
        pts = [p for p in timed if p.host_class == hc]
        varying = {k for p in pts for k in p.budget if len({json.dumps(q.budget.get(k)) for q in pts if q.method == p.method}) > 1}
        series = {m: [{"time": p.planning_time_s_mean, "rate": p.success_rate, "ci": p.ci95,
                       "label": _short_budget(p.budget, varying)} for p in pts if p.method == m]
                  for m in (*METHODS, *sorted({p.method for p in pts} - set(METHODS)))  # e.g. flat/cem
                  if any(p.method == m for p in pts)}
        host = host_label(pts[0].host)
        name = f"pareto_band{_band_file(band)}" + (f"_host{i + 1}" if i else "") + ".png"
        legend = ", ".join(f"{_short_budget({k: ''}, [k])} = {k}" for k in sorted(varying))
        caption = (f"Host: {host}. Planning wall time only (no simulation), mean over each point's trials. "
                   f"Filled markers: frontier points; hollow: other budgets" + (f"; labels: {legend}" if legend else "")
                   + f". Profile {profile}, commit {commit[:12]}.")
        plots.pareto_plot(series, out_dir / name, f"Diverse Maze D∈{_band_str(band)}: success vs planning time",
                          caption, paper_success={m: PAPER_MAZE_SUCCESS.get(m, {}).get(band) for m in series})
        doc.img(name, f"Success vs mean planning time per episode, D∈{_band_str(band)}, host {host}. "
                      + (f"Frontier labels: {legend}. " if legend else "")
                      + f"Points from {len(pts)} sweep artifacts (listed under 'All evaluated points').")
        front = [pts[j] for j in pareto_frontier([p.planning_time_s_mean for p in pts], [p.success_rate for p in pts])]
        if front:
            doc.p("Frontier over both methods on this host: " + "; ".join(
                f"{p.method} {budget_label(p.budget)} → {_pct(p.success_rate)}% at {_time_str(p.planning_time_s_mean)} s"
                for p in front) + ".")

    doc.h(3, "Plan pictures")
    panels = _plan_panels(best, layouts, band, max_plan_panels)
    if not panels:
        doc.p("No trials with executed paths (`xy`) in this band.")
        return
    name = f"plans_band{_band_file(band)}.png"
    keys = ", ".join(f"{m} `{best[m].artifact[:12]}`" for m in METHODS if best[m])
    plots.plan_figure(panels, out_dir / name,
                      f"Executed paths at each method's best budget; hierarchical subgoals decoded to (row, col) by "
                      f"the prober. Artifacts: {', '.join(f'{m} {best[m].artifact[:12]}' for m in METHODS if best[m])}; "
                      f"commit {commit[:12]}.",
                      title=f"Plans, D∈{_band_str(band)}")
    doc.img(name, f"Plans at each method's best budget in D∈{_band_str(band)} (sweep artifacts {keys}). "
                  "Green: start; yellow star: goal; hollow circles: high-level subgoals (prober-decoded).")
    if layouts is None:
        doc.p("The layouts artifact is missing: walls are not drawn.")


def _cell(p: Point) -> str:
    return f"{_pct(p.success_rate)} {_ci_str(p.ci95)} ({p.n}) {_time_str(p.planning_time_s_mean)} s"


def _trial_id(t: TrialRecord) -> tuple:
    return t.layout, t.start, t.goal


def _plan_panels(best: dict[str, Point | None], layouts: dict[str, list[str]] | None, band: tuple[int, int],
                 max_panels: int) -> list[dict]:
    """Pick trials to draw: the same start/goal under both methods, hierarchical wins first."""
    by_method = {m: {_trial_id(t): t for t in best[m].trials if t.xy} for m in METHODS if best[m]}
    ids = list(dict.fromkeys(i for trials in by_method.values() for i in trials))

    def rank(i: tuple) -> tuple:
        h = by_method.get("hierarchical", {}).get(i)
        f = by_method.get("flat", {}).get(i)
        both = h is not None and f is not None
        h_wins = both and h.success and not f.success
        has_sub = bool(h and h.subgoals_xy)
        return (not h_wins, not both, not has_sub, not (h or f).success)

    panels = []
    for i in sorted(ids, key=rank)[:max_panels]:
        layout_name, start, goal = i
        paths, trial_no = [], None
        for m in METHODS:
            t = by_method.get(m, {}).get(i)
            if t is not None:
                paths.append({"method": m, "xy": t.xy, "subgoals": t.subgoals_xy, "success": t.success})
                trial_no = t.trial
        rows = _layout_rows(layouts, layout_name)
        panels.append({"layout": rows, "start": start, "goal": goal, "paths": paths,
                       "title": f"{layout_name} trial {trial_no}, D∈{_band_str(band)}"})
    return panels


def _layout_rows(layouts: dict | None, name: str | None) -> list[str] | None:
    if not layouts or name is None:
        return None
    for split in ("test", "train"):
        if name in (layouts.get(split) or {}):
            return layouts[split][name]
    return layouts.get(name) if isinstance(layouts.get(name), list) else None


def _per_layout_section(doc: Doc, points: list[Point], bands: list[tuple[int, int]]) -> None:
    doc.h(2, "Per-layout breakdown (best budget of each method)")
    if not points:
        doc.p("No evaluated points.")
        return
    for band in bands:
        best = {m: best_point([p for p in points if p.band == band and p.method == m]) for m in METHODS}
        names = sorted({t.layout for bp in best.values() if bp for t in bp.trials})
        if not names:
            continue
        rows = []
        for name in names:
            row = [name]
            for m in METHODS:
                ts = [t for t in best[m].trials if t.layout == name] if best[m] else []
                k = sum(t.success for t in ts)
                row.append(f"{k}/{len(ts)}" if ts else "–")
            rows.append(row)
        doc.h(3, f"D∈{_band_str(band)}")
        doc.table(["layout", "flat successes / trials", "hierarchical successes / trials"], rows)


# -- diagnostics -----------------------------------------------------------------------------
# The curves of diagnostics.json as hwm.diagnostics writes them: block -> its x key and its curves' keys
CURVES = {
    "cost_vs_distance": ("d", ("cost",)),
    "prediction": ("horizon", ("model_err", "copy_err")),
    "highlevel_vs_lowlevel": ("horizon", ("highlevel_err", "lowlevel_err", "copy_err")),
}
CURVE_LABELS = {"cost": "mean cost", "model_err": "low-level rollout", "lowlevel_err": "low-level rollout",
                "highlevel_err": "high-level steps", "copy_err": "no-change baseline"}


def curves(diagnostics: dict[str, Any], block: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The named block's curves, {y key: (x, y)} in the file's order; {} when the block is absent.
    A curve with a non-finite value or of another length than x is left out."""
    x_key, y_keys = CURVES[block]
    d = diagnostics.get(block)
    if not isinstance(d, dict) or not isinstance(d.get(x_key), list):
        return {}
    x = np.asarray(d[x_key], float)
    return {k: (x, np.asarray(v, float)) for k, v in d.items()
            if k in y_keys and isinstance(v, list) and len(v) == len(x) and all(_is_number(e) for e in v)}


def _lookup(d: dict[str, Any], path: str) -> Any:
    """The value at a dotted path of diagnostics.json (``"prober.test_err_cells"``), else None."""
    v: Any = d
    for part in path.split("."):
        v = v.get(part) if isinstance(v, dict) else None
    return v


LEVEL_NAMES = {"low": "low level (PLDM, train_pldm)", "high": "high level (HWM, train_hwm)"}
_NOT_LOSS_CURVES = {"step", "lr", "step_s"}  # metrics.npz arrays that are not loss terms


def _diagnostics_section(doc: Doc, out_dir: Path, trainings: dict[str, TrainingRecord | None], commit: str,
                         profile: str) -> None:
    doc.h(2, "Model diagnostics")
    present = {lvl: r for lvl, r in trainings.items() if r is not None}
    for lvl in ("low", "high"):
        if lvl not in present:
            doc.p(f"No {LEVEL_NAMES[lvl]} artifact among the inputs: its diagnostics are missing.")
        elif present[lvl].missing:
            doc.p(f"{LEVEL_NAMES[lvl]} `{present[lvl].key[:12]}`: missing or unreadable "
                  + ", ".join(f"`{m}`" for m in present[lvl].missing) + ".")
    keys = ", ".join(f"{lvl} `{r.key[:12]}`" for lvl, r in present.items())
    foot = f"Artifacts: {', '.join(f'{lvl} {r.key[:12]}' for lvl, r in present.items())}; profile {profile}, commit {commit[:12]}."
    low = present["low"].diagnostics if "low" in present else {}
    high = present["high"].diagnostics if "high" in present else {}

    doc.h(3, "Training curves")
    levels = {LEVEL_NAMES.get(lvl, lvl): {k: v for k, v in r.metrics.items() if k not in _NOT_LOSS_CURVES or k == "step"}
              for lvl, r in present.items() if r.metrics}
    if levels:
        plots.training_curves(levels, out_dir / "training_curves.png", foot)
        doc.img("training_curves.png", f"Training losses of both levels: total loss and each term (artifacts {keys}).")
    else:
        doc.p("No `metrics.npz` in the inputs: no training curves.")

    doc.h(3, "Prober error")
    prober = {}
    for lvl, d in (("low", low), ("high", high)):
        for split in ("test", "train"):
            v = _lookup(d, f"prober.{split}_err_cells")
            if _is_number(v):
                prober[f"{lvl} level: {split}"] = float(v)
    if prober:
        plots.bar_plot(prober, out_dir / "prober_error.png", "Position prober (latent → agent position): error",
                       "mean position error [cells]", foot,
                       reference=(SUCCESS_RADIUS_CELLS, f"success radius ({SUCCESS_RADIUS_CELLS} cells)"))
        doc.img("prober_error.png", f"Prober error on held-out probe episodes (test) and its training split "
                                    f"(artifacts {keys}); the dashed line is the success radius: subgoals decoded "
                                    "with a larger error would be drawn in the wrong place.")
    else:
        doc.p("No prober error (`prober.test_err_cells`) in any diagnostics.json.")

    doc.h(3, "Latent cost vs distance")
    cost = {}
    for lvl, d in (("low", low), ("high", high)):
        for k, v in curves(d, "cost_vs_distance").items():
            cost[_series_name(lvl, k)] = v
    if cost:
        random_cost = _lookup(low, "cost_vs_distance.cost_random")
        plots.line_plot(cost, out_dir / "cost_vs_distance.png", "Mean latent cost between states d cells apart",
                        "grid (BFS) distance d [cells]", "mean latent cost", foot,
                        dashed=[k for k in cost if k.startswith("[train_hwm]")],
                        hline=(float(random_cost), "random pairs, same layout") if _is_number(random_cost) else None)
        doc.img("cost_vs_distance.png", "The planner's cost must grow with distance over the distances it needs "
                                        f"(artifacts {keys}).")
    else:
        doc.p("No `cost_vs_distance` in any diagnostics.json.")

    doc.h(3, "Prediction error vs horizon: low level vs high level")
    err = {}
    for lvl, d, block in (("low", low, "prediction"), ("high", high, "highlevel_vs_lowlevel")):
        for k, v in curves(d, block).items():
            err[_series_name(lvl, k)] = v
    crossover = _lookup(high, "highlevel_vs_lowlevel.crossover_horizon")
    if err:
        plots.line_plot(err, out_dir / "pred_error_vs_horizon.png", "Latent prediction error vs horizon",
                        "prediction horizon [environment steps]", "latent prediction error (planner cost)", foot,
                        vline=(float(crossover), f"crossover horizon = {crossover:g}") if _is_number(crossover) else None,
                        dashed=[k for k in err if k.startswith("[train_hwm]")])
        doc.img("pred_error_vs_horizon.png", "Error to the true future latent: low-level autoregressive rollouts "
                                             "vs high-level steps (one per stride) and the no-change baseline; solid: "
                                             "train_pldm's diagnostics, dashed: train_hwm's "
                                             f"(artifacts {keys}).")
        if "high" in present and not _is_number(crossover):
            doc.p("Crossover horizon: none recorded (the high level was not more accurate than the low level at "
                  "any measured horizon, or the high-level diagnostics are missing).")
    else:
        doc.p("No prediction-error curves (`prediction` / `highlevel_vs_lowlevel`) in any diagnostics.json.")

    discrimination = _lookup(low, "action_discrimination.random_better_fraction")
    if isinstance(discrimination, dict) and discrimination:
        doc.h(3, "Does the model see its actions?")
        doc.p("From a recorded state, the recorded H actions (which reached the frame H steps later) compete "
              "with random action sequences; the table gives the fraction of random sequences the model's cost "
              "ranks closer to that frame. 0 = the model knows which actions reach a goal; 0.5 = blind, and a "
              "planner using it can do no better than random actions.")
        doc.table(["horizon H [steps]", "random sequences ranked better"],
                  [[str(h), _fmt_scalar(v)] for h, v in discrimination.items()])

    scalars = [[LEVEL_NAMES.get(lvl, lvl), f"`{k}`", _fmt_scalar(v)] for lvl, r in present.items()
               for k, v in _flat_scalars(r.diagnostics)]
    if scalars:
        doc.h(3, "Scalar diagnostics")
        doc.table(["level", "name", "value"], scalars)


def _flat_scalars(d: dict[str, Any], prefix: str = "", depth: int = 2) -> list[tuple[str, Any]]:
    """Numbers, strings and booleans of diagnostics.json, two levels deep (``prober.test_err_cells``)."""
    out = []
    for k, v in sorted(d.items()):
        if k == "config":  # the model config is long and lives in model.npz too
            continue
        if _is_number(v) or isinstance(v, (str, bool)):
            out.append((prefix + k, v))
        elif isinstance(v, dict) and depth > 1:
            out += _flat_scalars(v, f"{prefix}{k}.", depth - 1)
    return out


def _series_name(level: str, key: str) -> str:
    stage = {"low": "train_pldm", "high": "train_hwm"}.get(level, level)
    return f"[{stage}] {CURVE_LABELS[key]}"


def _fmt_scalar(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


# -- points table, CSV -----------------------------------------------------------------------
def _points_section(doc: Doc, points: list[Point], missing: list[dict], missing_source: str,
                    problems: list[dict]) -> None:
    doc.h(2, "All evaluated points")
    doc.table(["band", "method", "budget", "n", "successes", "success %", "95% CI %", "mean plan time [s]",
               "host", "profile", "trials", "sweep artifact"],
              [[_band_str(p.band), p.method, budget_label(p.budget), p.n, p.successes, _pct(p.success_rate),
                _ci_str(p.ci95), _time_str(p.planning_time_s_mean), host_label(p.host, with_hostname=True),
                p.profile, f"`{p.trials_ref[:12]}`", f"`{p.artifact[:12]}`"] for p in points])
    doc.h(2, "Missing sweep points")
    doc.p(f"Expected points: {missing_source}.")
    if missing:
        doc.table(["band", "method", "budget"],
                  [[_band_str(_band(m["band"])), m["method"], budget_label(m["budget"])] for m in missing])
    else:
        doc.p("None: every expected point was evaluated.")
    if problems:
        doc.h(3, "Sweep artifacts that could not be used")
        doc.table(["artifact", "params", "problem"],
                  [[f"`{q['artifact'][:12]}`", json.dumps(q["params"], sort_keys=True), q["problem"]] for q in problems])


TRIAL_COLUMNS = ["artifact", "method", "band_lo", "band_hi", "budget", "profile", "host", "trials", "trial",
                 "layout", "trial_band_lo", "trial_band_hi", "start_row", "start_col", "goal_row", "goal_col",
                 "success", "steps", "final_distance", "planning_time_s", "n_replans", "replan_time_s_mean"]


def _write_trials_csv(path: Path, points: list[Point]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(TRIAL_COLUMNS)
        for p in points:
            for t in p.trials:
                w.writerow([p.artifact, p.method, p.band[0], p.band[1], json.dumps(p.budget, sort_keys=True),
                            p.profile, host_label(p.host, with_hostname=True), p.trials_ref, t.trial, t.layout,
                            *t.band, *t.start, *t.goal, int(t.success), t.steps, t.final_distance,
                            t.planning_time_s, len(t.replan_times_s),
                            f"{np.mean(t.replan_times_s):.6g}" if t.replan_times_s else ""])


# -- loaders: artifact directories -> records ------------------------------------------------
def load_sweep_dir(path: Path, key: str, params: dict[str, Any] | None = None) -> SweepRecord:
    """The sweep artifact's record; an absent or malformed results.json becomes its ``error``."""
    rec = SweepRecord(key=key, params=dict(params or {}))
    try:
        rec.results = SweepResults.from_json((Path(path) / "results.json").read_text())
    except FileNotFoundError:
        rec.error = "no results.json"
    except ValueError as e:  # the one-line reason, e.g. "results.json: missing field 'planner'"
        rec.error = str(e)
    return rec


def load_training_dir(path: Path, key: str) -> TrainingRecord:
    rec = TrainingRecord(key=key)
    path = Path(path)
    try:
        with np.load(path / "metrics.npz", allow_pickle=False) as z:
            rec.metrics = {k: z[k] for k in z.files if z[k].ndim == 1 and np.issubdtype(z[k].dtype, np.number)}
    except FileNotFoundError:
        rec.missing.append("metrics.npz")
    except (ValueError, OSError) as e:
        rec.missing.append(f"metrics.npz ({e})")
    try:
        d = json.loads((path / "diagnostics.json").read_text())
        rec.diagnostics = d if isinstance(d, dict) else {}
    except FileNotFoundError:
        rec.missing.append("diagnostics.json")
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        rec.missing.append(f"diagnostics.json ({e})")
    return rec


def load_layouts_file(path: Path) -> dict[str, Any] | None:
    try:
        d = json.loads(Path(path).read_text())
    except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return d if isinstance(d, dict) else None
