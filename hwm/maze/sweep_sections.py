"""The report's sections on the sweep: the overview against the paper and the ladder of reference
rows, one section per distance band (best budgets, matched budgets, Pareto plots, plan pictures),
and the per-layout breakdown."""
from __future__ import annotations

import json
import math
from pathlib import Path

from hwm.analysis import plots
from hwm.maze.aggregate import Point, best_point, best_within_time, choice_problem
from hwm.analysis.document import Doc
from hwm.analysis.labels import (band_file, band_str, budget_label, ci_str, host_label, method_label, pct, short_budget,
                                 time_str)
from hwm.maze.results import TrialRecord
from hwm.analysis.stats import paired, pareto_frontier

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
# every row of the ladder the overview shows, bottom (chance) to top (ceilings); see hwm.maze.oracles
LADDER = ("random", "flat", "flat/cem", "hierarchical", "bfs", "oracle")
# each row's text starts with the method's short name (labels.METHOD_NAMES), as the plots' legends do
LADDER_LABELS = {
    "random": "chance: MPPI with a goal-blind cost",
    "flat": "flat (learned {model}, MPPI)",
    "flat/cem": "flat CEM (learned {model}, CEM)",
    "hierarchical": "hierarchical (learned HWM over the {model})",
    "bfs": "BFS subgoals: BFS-path subgoals → learned {model} (manual subgoals, §5.1)",
    "oracle": "simulator (ceiling): the simulator as world model, Euclidean cost (flat)",
}
SHARES = (("flat", "oracle"), ("hierarchical", "bfs"), ("hierarchical", "oracle"))  # learned / its ceiling


def ladder(points: list[Point]) -> list[str]:
    """The rows to show: the ladder's, then any other method the sweep ran (e.g. hierarchical/cem)."""
    return [*LADDER, *sorted({p.method for p in points} - set(LADDER))]


def method_legend(method: str, low_model: str) -> str:
    """A plot's legend entry: the short name, then what it is (the low level named by its model)."""
    what = {"random": "MPPI, goal-blind cost", "flat": f"{low_model}, one-level MPPI",
            "flat/cem": f"{low_model}, one-level CEM", "hierarchical": f"HWM over the {low_model}",
            "bfs": f"BFS-path subgoals, {low_model}", "oracle": "as world model, Euclidean cost"}.get(method)
    return f"{method_label(method)} ({what})" if what else method_label(method)


def overview_section(doc: Doc, points: list[Point], bands: list[tuple[int, int]],
                     low_model: str = "low-level model") -> None:
    doc.h(2, "Success rate per band on the test trials (each method's budget chosen on the validation trials)")
    header = ["method"]
    for b in bands:
        header += [f"D∈{band_str(b)} ours % [95% CI] (n)", f"D∈{band_str(b)} paper's %"]
    rows = []
    rows_shown = ladder(points)
    best = {(m, b): best_point([p for p in points if p.band == b and p.method == m]) for m in rows_shown for b in bands}
    for m in rows_shown:
        if m not in METHODS and not any(best[m, b] for b in bands):
            continue
        row = [LADDER_LABELS.get(m, method_label(m)).format(model=low_model)]
        for b in bands:
            bp = best[m, b]
            row.append(f"{pct(bp.success_rate)} {ci_str(bp.ci95)} ({bp.n})" if bp else
                       choice_problem([p for p in points if p.band == b and p.method == m]))
            row.append(_paper_pct(m, b))
        rows.append(row)
    for learned, ceiling in SHARES:
        if any(best[learned, b] and best[ceiling, b] for b in bands):
            row = [f"share of the ceiling: {method_label(learned)} / {method_label(ceiling)}"]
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


def band_section(doc: Doc, out_dir: Path, band: tuple[int, int], points: list[Point],
                 layouts: dict[str, list[str]] | None, commit: str, profile: str, max_plan_panels: int,
                 low_model: str = "low-level model") -> None:
    doc.h(2, f"Band D∈{band_str(band)}")
    by_method = {m: [p for p in points if p.method == m] for m in ladder(points)}
    best = {m: best_point(ps) for m, ps in by_method.items()}
    _best_budget_table(doc, band, best)
    _matched_budget_table(doc, by_method, best)
    _pareto_plots(doc, out_dir, band, [p for p in points if p.split == "test"], commit, profile, low_model)
    _plan_pictures(doc, out_dir, band, best, layouts, commit, max_plan_panels)


def _best_budget_table(doc: Doc, band: tuple[int, int], best: dict[str, Point | None]) -> None:
    doc.h(3, "Each method's budget chosen on the validation trials, scored on the test trials")
    rows = []
    for m, bp in best.items():
        if bp is None and m not in METHODS:
            continue
        if bp is None:
            rows.append([method_label(m), "not evaluated", "", "", "", "", "", _paper_pct(m, band), ""])
            continue
        rows.append([method_label(m), budget_label(bp.budget), bp.n, bp.successes, pct(bp.success_rate), ci_str(bp.ci95),
                     time_str(bp.planning_time_s_mean), _paper_pct(m, band), f"`{bp.artifact[:12]}`"])
    if best["flat"] and best["hierarchical"]:
        ours = 100 * (best["hierarchical"].success_rate - best["flat"].success_rate)
        paper = [PAPER_MAZE_SUCCESS[m].get(band) for m in ("hierarchical", "flat")]
        paper_d = "n/a" if None in paper else f"{100 * (paper[0] - paper[1]):+.0f}"
        q = paired({t.trial: bool(t.success) for t in best["hierarchical"].trials},
                   {t.trial: bool(t.success) for t in best["flat"].trials})  # the same test trials
        rows.append(["hierarchical − flat", "", "", f"paired +{q.only_a} / −{q.only_b}, p = {q.p_value:.2g}",
                     f"{ours:+.1f}", "", "", paper_d, ""])
    doc.table(["method", "budget", "n", "successes", "success %", "95% CI %", "mean plan time / episode [s]",
               "paper's success %", "sweep artifact"], rows)
    doc.p("Where a method has several budgets, the one with the best success on the validation trials "
          "(drawn from other probe episodes) is shown on the test trials, so the figure is not optimistic by "
          "the choice; the Pareto plot below shows every budget's test point.")


def _matched_budget_table(doc: Doc, by_method: dict[str, list[Point]], best: dict[str, Point | None]) -> None:
    doc.h(3, "Matched budget")
    same = [(f, h) for f in by_method["flat"] for h in by_method["hierarchical"]
            if f.budget == h.budget and f.split == h.split == "test"]
    rows = []
    for f, h in same:
        rows.append([f"same budget: {budget_label(f.budget)}", _cell(f), _cell(h),
                     f"{100 * (h.success_rate - f.success_rate):+.1f}"])
    if best["hierarchical"] and by_method["flat"]:
        h = best["hierarchical"]
        same_host = [p for p in by_method["flat"] if p.host_class == h.host_class]
        f = best_within_time(same_host, h.planning_time_s_mean)
        rows.append([f"flat within hierarchical best's time (≤ {time_str(h.planning_time_s_mean)} s, same host class)",
                     _cell(f) if f else "no flat point that fast", _cell(h),
                     f"{100 * (h.success_rate - f.success_rate):+.1f}" if f else "–"])
    if best["flat"] and by_method["hierarchical"]:
        f = best["flat"]
        same_host = [p for p in by_method["hierarchical"] if p.host_class == f.host_class]
        h = best_within_time(same_host, f.planning_time_s_mean)
        rows.append([f"hierarchical within flat best's time (≤ {time_str(f.planning_time_s_mean)} s, same host class)",
                     _cell(f), _cell(h) if h else "no hierarchical point that fast",
                     f"{100 * (h.success_rate - f.success_rate):+.1f}" if h else "–"])
    if rows:
        doc.table(["comparison", "flat % [CI] (n) time", "hierarchical % [CI] (n) time", "Δ points"], rows)
    else:
        doc.p("Both methods are needed for a matched comparison; at least one was not evaluated in this band.")
    if by_method["flat"] and by_method["hierarchical"] and not same:
        doc.p("No budget was run by both methods (their budgets have different keys), so budgets are matched "
              "by planning time on the same host class.")


def _pareto_plots(doc: Doc, out_dir: Path, band: tuple[int, int], points: list[Point], commit: str,
                  profile: str, low_model: str) -> None:
    doc.h(3, "Success vs planning time (Pareto)")
    timed = [p for p in points if math.isfinite(p.planning_time_s_mean)]
    classes = sorted({p.host_class for p in timed}, key=lambda c: -sum(p.host_class == c for p in timed))
    if not timed:
        doc.p("No planning times recorded in this band: no Pareto plot.")
    elif len(classes) > 1:
        doc.p(f"Points come from {len(classes)} host classes (CPU model, threads, device); planning times are "
              "only comparable within one, so there is one plot per host class.")
    for i, hc in enumerate(classes):
        _pareto_plot(doc, out_dir, band, [p for p in timed if p.host_class == hc], i, commit, profile, low_model)


def _pareto_plot(doc: Doc, out_dir: Path, band: tuple[int, int], pts: list[Point], host_index: int, commit: str,
                 profile: str, low_model: str) -> None:
    """One host class's points: the plot (numbered after the first class) and its frontier in words."""
    varying = {k for p in pts for k in p.budget if len({json.dumps(q.budget.get(k)) for q in pts if q.method == p.method}) > 1}
    series = {m: [{"time": p.planning_time_s_mean, "rate": p.success_rate, "ci": p.ci95,
                   "label": short_budget(p.budget, varying)} for p in pts if p.method == m]
              for m in ladder(pts) if any(p.method == m for p in pts)}
    host = host_label(pts[0].host)
    name = f"pareto_band{band_file(band)}" + (f"_host{host_index + 1}" if host_index else "") + ".png"
    legend = ", ".join(f"{short_budget({k: ''}, [k])} = {k}" for k in sorted(varying))
    caption = (f"Host: {host}. Planning wall time only (no simulation), mean over each point's trials. "
               f"Filled markers: frontier points; hollow: other budgets" + (f"; labels: {legend}" if legend else "")
               + f". Profile {profile}, commit {commit[:12]}.")
    plots.pareto_plot(series, out_dir / name, f"Diverse Maze D∈{band_str(band)}: success vs planning time",
                      caption, paper_success={m: PAPER_MAZE_SUCCESS.get(m, {}).get(band) for m in series},
                      labels={m: method_legend(m, low_model) for m in series},
                      short_names={m: method_label(m) for m in series})
    doc.img(name, f"Success vs mean planning time per episode, D∈{band_str(band)}, host {host}. "
                  + (f"Frontier labels: {legend}. " if legend else "")
                  + f"Points from {len(pts)} sweep artifacts (listed under 'All evaluated points').")
    front = [pts[j] for j in pareto_frontier([p.planning_time_s_mean for p in pts], [p.success_rate for p in pts])]
    if front:
        doc.p("Frontier over every method on this host: " + "; ".join(
            f"{method_label(p.method)} {budget_label(p.budget)} → {pct(p.success_rate)}% at {time_str(p.planning_time_s_mean)} s"
            for p in front) + ".")


def _plan_pictures(doc: Doc, out_dir: Path, band: tuple[int, int], best: dict[str, Point | None],
                   layouts: dict[str, list[str]] | None, commit: str, max_plan_panels: int) -> None:
    doc.h(3, "Plan pictures")
    panels = _plan_panels(best, layouts, band, max_plan_panels)
    if not panels:
        doc.p("No trials with executed paths (`xy`) in this band.")
        return
    name = f"plans_band{band_file(band)}.png"
    keys = ", ".join(f"{m} `{best[m].artifact[:12]}`" for m in METHODS if best[m])
    plots.plan_figure(panels, out_dir / name,
                      f"Executed paths at each method's best budget; hierarchical subgoals decoded to (row, col) by "
                      f"the prober. Artifacts: {', '.join(f'{m} {best[m].artifact[:12]}' for m in METHODS if best[m])}; "
                      f"commit {commit[:12]}.",
                      title=f"Plans, D∈{band_str(band)}")
    doc.img(name, f"Plans at each method's best budget in D∈{band_str(band)} (sweep artifacts {keys}). "
                  "Green: start; yellow star: goal; hollow circles: high-level subgoals (prober-decoded).")
    if layouts is None:
        doc.p("The layouts artifact is missing: walls are not drawn.")


def _cell(p: Point) -> str:
    return f"{pct(p.success_rate)} {ci_str(p.ci95)} ({p.n}) {time_str(p.planning_time_s_mean)} s"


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
                       "title": f"{layout_name} trial {trial_no}, D∈{band_str(band)}"})
    return panels


def _layout_rows(layouts: dict | None, name: str | None) -> list[str] | None:
    if not layouts or name is None:
        return None
    for split in ("test", "train"):
        if name in (layouts.get(split) or {}):
            return layouts[split][name]
    return layouts.get(name) if isinstance(layouts.get(name), list) else None


def per_layout_section(doc: Doc, points: list[Point], bands: list[tuple[int, int]]) -> None:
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
        doc.h(3, f"D∈{band_str(band)}")
        doc.table(["layout", "flat successes / trials", "hierarchical successes / trials"], rows)

