"""The Push-T report: success per d and method with Clopper–Pearson intervals beside the paper's
numbers, a Pareto plot of success vs planning time at d = 50 (the paper's figure), and plan
pictures (the block's start, goal, executed path and final pose)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from hwm.analysis.document import Doc
from hwm.analysis.labels import ci_str, host_label, pct, time_str
from hwm.analysis.pusht_results import PushTSweepResults
from hwm.analysis.stats import clopper_pearson

# The paper's Table (§4.2): CEM success on Push-T, start and goal d steps apart, its best budget.
PAPER = {"flat": {25: 0.84, 50: 0.55, 75: 0.17}, "hierarchical": {25: 0.89, 50: 0.78, 75: 0.61}}
ROW_NAMES = {"random": "chance (CEM, goal-blind cost)",
             "flat_agent_only": "baseline: flat (learned), the agent's position only (no block in the cost)",
             "oracle": "simulator + state cost (ceiling)",
             "oracle_subgoals": "simulator + state cost, demonstration subgoals",
             "flat_uniform": "flat (learned), unweighted keypoint cost",
             "flat": "flat (learned)", "subgoals": "demonstration subgoals → learned low level",
             "hierarchical": "hierarchical (learned)"}
LADDER = tuple(ROW_NAMES)  # the table's row order


def row_of(res: PushTSweepResults) -> str:
    """The table row: the method, or its ablation of the keypoint cost (stages/pusht_plan)."""
    cost = res.params.get("keypoint_cost", "predictability")
    return res.method if cost == "predictability" else f"{res.method}_{cost}"


def summarise(res: PushTSweepResults) -> dict:
    wins, n = sum(t.success for t in res.trials), len(res.trials)
    return {"method": row_of(res), "d": res.d, "budget": res.budget, "n": n, "successes": wins, "rate": wins / n,
            "ci": clopper_pearson(wins, n), "time": float(np.mean([t.planning_time_s for t in res.trials])),
            "host": host_label(res.host), "job_key": res.job_key}


def build_pusht_report(out_dir: Path, results: list[PushTSweepResults], profile: str, provenance: dict) -> dict:
    points = [summarise(r) for r in results]
    ds = sorted({p["d"] for p in points})
    doc = Doc()
    doc.h(1, f"Push-T: flat vs hierarchical planning (profile {profile})")
    doc.p("Closed-loop success in the simulator: start and goal are states d env steps apart on held-out "
          "scripted trajectories; success is DINO-WM's test (agent and block positions within 20 units, one "
          "norm; block angle within π/9) at any step of a budget of 2d env steps. CEM plans 5 steps of 5 env "
          "actions and replans after each. Intervals: 95% Clopper–Pearson. The simulator row steps the "
          "Python physics once per sampled action, ~100× a learned model's cost per sample, so it is planned at "
          "smaller CEM budgets: it bounds what any world model reaches at those budgets, not at the learned rows'. "
          "The two subgoal rows hand the planner the held-out trajectory's own states every 25 steps as "
          "subgoals (the next one once the current is reached by the success test, or after 50 env steps): "
          "what a perfect high level would give, with the simulator or with the learned low level. The "
          "baseline plans the agent's goal position alone: on scripted trajectories the agent's goal lies "
          "behind the block's, so walking there pushes the block along; a row above it uses the block.")
    _success_table(doc, points, ds)
    _points_table(doc, points)
    figures = []
    if any(p["d"] == 50 for p in points):
        figures.append(_pareto(out_dir, [p for p in points if p["d"] == 50], profile))
        doc.img(figures[-1], "success vs mean planning time per episode at d = 50")
    for d in ds:
        for method in LADDER[1:]:
            best = max((r for r in results if r.d == d and row_of(r) == method), key=lambda r: summarise(r)["rate"],
                       default=None)
            if best is not None:
                figures.append(_plan_picture(out_dir, best))
                doc.img(figures[-1], f"d = {d}: block start (grey), goal (green), final pose (blue) and path, "
                                     f"{ROW_NAMES[method]} ({_budget(best.budget)}), first trials")
    doc.h(2, "Provenance")
    doc.items([f"{k}: `{v}`" for k, v in provenance.items() if k != "inputs"])
    (out_dir / "report.md").write_text(doc.markdown())
    (out_dir / "report.html").write_text(doc.html(out_dir, f"Push-T report ({profile})"))
    summary = {"profile": profile, "points": [{**p, "ci": list(p["ci"])} for p in points],
               "files": ["report.md", "report.html", "summary.json", *figures]}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def _budget(b: dict) -> str:
    low = f"{b['samples']}×{b['iterations']}, H={b['horizon']}"
    return f"high {b['hl_samples']}×{b['hl_iterations']}, H={b['hl_horizon']}; low {low}" if "hl_samples" in b else low


def _success_table(doc: Doc, points: list[dict], ds: list[int]) -> None:
    """Per method its best budget per d, beside the paper's."""
    header = ["method"] + [f"d = {d}" for d in ds]
    rows = []
    for method in LADDER:
        cells = []
        for d in ds:
            mine = [p for p in points if p["method"] == method and p["d"] == d]
            if not mine:
                cells.append("–")
                continue
            b = max(mine, key=lambda p: (p["rate"], -p["time"]))
            cells.append(f"{pct(b['rate'], 0)}% {ci_str(b['ci'])} ({time_str(b['time'])} s, n={b['n']})")
        if any(c != "–" for c in cells):
            rows.append([ROW_NAMES[method]] + cells)
    for method in ("flat", "hierarchical"):
        rows.append([f"paper: {method} (DINO-WM features, GPU)"] + [f"{pct(PAPER[method].get(d), 0)}%" for d in ds])
    doc.h(2, "Success rate, best budget per method (planning s/episode)")
    doc.table(header, rows)


def _points_table(doc: Doc, points: list[dict]) -> None:
    doc.h(2, "Every sweep point")
    doc.table(["method", "d", "CEM budget", "success", "95% CI", "planning s/episode", "host"],
              [[ROW_NAMES[p["method"]], p["d"], _budget(p["budget"]), f"{p['successes']}/{p['n']}", ci_str(p["ci"]),
                time_str(p["time"]), p["host"]] for p in sorted(points, key=lambda p: (p["d"], p["method"], p["time"]))])


def _pareto(out_dir: Path, points: list[dict], profile: str) -> str:
    from hwm.analysis.plots import pareto_plot

    series: dict[str, list[dict]] = {}
    for p in points:
        series.setdefault(ROW_NAMES[p["method"]], []).append(
            {"time": p["time"], "rate": p["rate"], "ci": p["ci"], "label": _budget(p["budget"])})
    name = "pusht_pareto_d50.png"
    pareto_plot(series, out_dir / name, f"Push-T, d = 50 ({profile})",
                "Each point is one CEM budget; planning times on one CPU host.")
    return name


def _plan_picture(out_dir: Path, res: PushTSweepResults, n: int = 4) -> str:
    import matplotlib.pyplot as plt

    from hwm.envs.pusht import WINDOW, t_shapes

    def outline(ax, q, color, lw):
        c, s = math.cos(q[4]), math.sin(q[4])
        for poly in t_shapes():
            pts = np.asarray(poly) @ np.array([[c, s], [-s, c]]) + q[2:4]
            ax.fill(pts[:, 0], pts[:, 1], fc=color, ec=color, alpha=0.35, lw=lw)

    trials = res.trials[:n]
    fig, axes = plt.subplots(1, len(trials), figsize=(3.2 * len(trials), 3.4), squeeze=False)
    for ax, t in zip(axes[0], trials):
        outline(ax, t.start_qpos, "#888888", 1)
        outline(ax, t.goal_qpos, "#2ca02c", 1)
        outline(ax, t.final_qpos, "#1f77b4", 1)
        path = np.asarray(t.block_xy)
        ax.plot(path[:, 0], path[:, 1], color="#d62728", lw=1.2)
        ax.plot(*t.goal_qpos[:2], "x", color="#2ca02c", ms=8)
        ax.plot(*t.final_qpos[:2], "o", color="#1f77b4", ms=5)
        ax.set_xlim(0, WINDOW)
        ax.set_ylim(WINDOW, 0)  # table y points down, as rendered
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"trial {t.trial}: {'success' if t.success else 'miss'}, {t.steps} steps", fontsize=9)
    name = f"pusht_plans_{row_of(res)}_d{res.d}.png"
    fig.tight_layout()
    fig.savefig(out_dir / name, dpi=100)
    plt.close(fig)
    return name
