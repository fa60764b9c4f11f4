"""The Push-T report: success per d and row on the test trials, each row's configuration chosen on
the validation trials (hwm.analysis.selection), beside chance, the simulator's ceiling and the
paper's numbers; the lenient any-step figure beside the strict one; paired differences where a row
is compared with another; a Pareto plot of success vs planning time per d; plan pictures."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from hwm.analysis.document import Doc
from hwm.analysis.labels import ci_str, host_label, pct, time_str
from hwm.pusht.results import PushTSweepResults
from hwm.analysis.selection import TEST, VALIDATION, Reading, SelectionError, chosen_by_row
from hwm.analysis.stats import clopper_pearson, paired

# The paper's Table (§4.2): CEM success on Push-T, start and goal d steps apart, its best budget.
PAPER = {"flat": {25: 0.84, 50: 0.55, 75: 0.17}, "hierarchical": {25: 0.89, 50: 0.78, 75: 0.61}}
ROW_NAMES = {"random": "chance (CEM, goal-blind cost)",
             "oracle_agent_only": "simulator, the agent's goal position only (no block in the cost)",
             "flat_agent_only": "baseline: flat (learned), the agent's goal position only",
             "oracle": "simulator + state cost (ceiling)",
             "oracle_subgoals": "simulator + state cost, demonstration subgoals",
             "flat": "flat (learned)", "subgoals": "demonstration subgoals → learned low level",
             "hierarchical": "hierarchical (learned)",
             "flat_env_box": "ablation: flat (learned), actions in the env's whole box, not its data's",
             "subgoals_env_box": "ablation: demonstration subgoals → learned low level, the env's whole action box"}
LADDER = tuple(ROW_NAMES)  # the table's row order
# (row a, row b): the comparisons the report makes, each shown as paired differences on shared trials
PAIRS = (("hierarchical", "flat"), ("flat", "flat_agent_only"), ("hierarchical", "flat_agent_only"),
         ("subgoals", "flat"), ("oracle_subgoals", "subgoals"), ("oracle", "flat"), ("oracle_agent_only", "flat_agent_only"),
         ("flat", "flat_env_box"), ("subgoals", "subgoals_env_box"))


def row_of(res: PushTSweepResults) -> str:
    """The table row: the method; the agent-only cost is its own row (a baseline), the plain and the
    weighted keypoint costs are candidates of one flat row (a choice made on validation trials); a
    learned row planned in the env's whole action box, not its data's, is its own row (an ablation)."""
    cost = res.params.get("keypoint_cost", "predictability")
    row = f"{res.method}_agent_only" if cost == "agent_only" else res.method
    return f"{row}_env_box" if res.params.get("action_box", "data") == "env" else row


def config_of(res: PushTSweepResults) -> str:
    return json.dumps({"budget": res.budget, "cost": res.params.get("keypoint_cost", "predictability")}, sort_keys=True)


def summarise(res: PushTSweepResults) -> dict:
    wins, n = sum(t.success for t in res.trials), len(res.trials)
    lenient = sum(t.success_any_step for t in res.trials)
    return {"method": row_of(res), "d": res.d, "split": res.split, "budget": res.budget,
            "cost": res.params.get("keypoint_cost", "predictability"), "config": config_of(res), "n": n,
            "successes": wins, "rate": wins / n, "ci": clopper_pearson(wins, n),
            "successes_any_step": lenient, "ci_any_step": clopper_pearson(lenient, n), "max_steps": res.max_steps,
            "time": float(np.mean([t.planning_time_s for t in res.trials])), "host": host_label(res.host),
            "job_key": res.job_key, "solved": {t.trial: t.success for t in res.trials},
            "replicate": int(res.params.get("replicate", 0))}


READ = Reading(split=lambda p: p["split"], config=lambda p: p["config"], rate=lambda p: p["rate"], time=lambda p: p["time"])


def build_pusht_report(out_dir: Path, results: list[PushTSweepResults], profile: str, provenance: dict,
                       horizons: dict | None = None) -> dict:
    """horizons: {training seed: hwm.pusht.training.highlevel_vs_lowlevel's dict} (the §5.2 table)."""
    every = [summarise(r) for r in results]
    seeds = sorted({p["replicate"] for p in every})
    points = [p for p in every if p["replicate"] == seeds[0]]  # the main tables: the first training seed
    test = [p for p in points if p["split"] == TEST]
    ds = sorted({p["d"] for p in test})
    chosen = chosen_by_row(points, lambda p: (p["method"], p["d"]), READ)
    doc = Doc()
    doc.h(1, f"Push-T: flat vs hierarchical planning (profile {profile})")
    doc.p("Closed-loop success in the simulator on the **test** trials: start and goal are states d env steps "
          "apart on held-out scripted trajectories; success is DINO-WM's test (agent and block positions within "
          "20 units, one norm; block angle within π/9), tested where an executed chunk of 5 env steps ends, as "
          "DINO-WM's MPC tests it, within an episode budget of 2d env steps. CEM plans steps of 5 env actions and "
          "replans after each. Where a row has several configurations (CEM budgets, horizons, keypoint cost "
          "weights), the one shown was chosen on the **validation** trials, drawn from other held-out episodes; "
          "every configuration's test point stays in the Pareto plots and the table of every point. Intervals: "
          "95% Clopper–Pearson. The simulator rows step the Python physics once per sampled action, ~100× a "
          "learned model's cost, so they plan at smaller budgets and on the first test trials only. The subgoal "
          "rows hand the planner the held-out trajectory's own states every 25 steps (the next one once the "
          "current passes the success test, or after 50 env steps): a perfect high level. The agent-only rows "
          "plan the agent's goal position alone: on scripted trajectories the agent's goal lies behind the "
          "block's, so walking there pushes the block along; a row above them uses the block.")
    _success_table(doc, chosen, ds, "success", "Success on test trials (strict: tested where a chunk ends)")
    _success_table(doc, chosen, ds, "successes_any_step", "Lenient: success at any env step (the same runs)")
    _paired_table(doc, chosen, ds)
    if len(seeds) > 1:
        _seeds_table(doc, every, seeds)
    _selection_table(doc, points, chosen)
    if horizons:
        _horizon_table(doc, horizons)
    figures = []
    for d in ds:
        figures.append(_pareto(out_dir, [p for p in test if p["d"] == d], profile, d))
        doc.img(figures[-1], f"success vs mean planning time per episode at d = {d} (test trials, every configuration)")
    by_key = {r.job_key: r for r in results}
    for (method, d), c in sorted(chosen.items(), key=lambda kv: (kv[0][1], LADDER.index(kv[0][0]))):
        if not isinstance(c, SelectionError) and method != "random":
            best = by_key[c["job_key"]]
            figures.append(_plan_picture(out_dir, best))
            doc.img(figures[-1], f"d = {d}: block start (grey), goal (green), final pose (blue) and path, "
                                 f"{ROW_NAMES[method]} ({_budget(best.budget)}), first test trials")
    _points_table(doc, points)
    doc.h(2, "Provenance")
    doc.items([f"{k}: `{v}`" for k, v in provenance.items() if k != "inputs"])
    (out_dir / "report.md").write_text(doc.markdown())
    (out_dir / "report.html").write_text(doc.html(out_dir, f"Push-T report ({profile})"))
    strip = lambda p: {**{k: v for k, v in p.items() if k != "solved"}, "ci": list(p["ci"]),  # noqa: E731
                       "ci_any_step": list(p["ci_any_step"])}
    summary = {"profile": profile, "points": [strip(p) for p in every],
               "chosen": [{"method": m, "d": d, **({"error": str(c)} if isinstance(c, SelectionError) else strip(c))}
                          for (m, d), c in sorted(chosen.items(), key=lambda kv: (kv[0][1], kv[0][0]))],
               "files": ["report.md", "report.html", "summary.json", *figures]}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def _horizon_table(doc: Doc, horizons: dict) -> None:
    """The paper's §5.2 question on held-out windows: does the high level predict far frames better
    than the low level's own rollout? (Where it does not, its subgoals cannot beat flat planning.)"""
    doc.h(2, "Prediction error by horizon: the high level vs the low level's rollout (§5.2)")
    doc.p("Held-out windows; the high level's waypoints every 10 env steps (its macro-actions encoded from the "
          "window's own actions) against the low level rolled out over the same actions, and nothing moving; "
          "mean error of the block's position (table units) and angle, and of the agent's position, against the "
          "encoded frame there. The paper: the low level is better up to 1 s, the high level from 1.5 s.")
    rows = []
    for seed, h in sorted(horizons.items()):
        for i, t in enumerate(h["env_steps"]):
            rows.append([str(seed), f"{t} ({t / 10:.0f} s)"] + [
                f"{h[k]['block_units'][i]:.1f} / {h[k]['angle_deg'][i]:.1f}° / {h[k]['agent_units'][i]:.1f}"
                for k in ("high", "low", "copy")])
    doc.table(["training seed", "env steps", "high level", "low level", "nothing moves"], rows)


def _budget(b: dict) -> str:
    low = f"{b['samples']}×{b['iterations']}, H={b['horizon']}"
    return f"high {b['hl_samples']}×{b['hl_iterations']}, H={b['hl_horizon']}; low {low}" if "hl_samples" in b else low


def _config_label(p: dict) -> str:
    return _budget(p["budget"]) + ("" if p["cost"] == "predictability" else f", {p['cost']} cost")


def _success_table(doc: Doc, chosen: dict, ds: list[int], key: str, title: str) -> None:
    """Per row its chosen test point per d, beside the paper's."""
    rows = []
    budgets = {d: next((c["max_steps"] for (m, dd), c in chosen.items() if dd == d and isinstance(c, dict)), 2 * d) for d in ds}
    header = ["row"] + [f"d = {d} ({budgets[d]} env steps)" for d in ds]
    for method in LADDER:
        cells = []
        for d in ds:
            c = chosen.get((method, d))
            if c is None:
                cells.append("–")
            elif isinstance(c, SelectionError):
                cells.append(f"not chosen: {c}")
            else:
                k = c["successes"] if key == "success" else c[key]
                ci = c["ci"] if key == "success" else c["ci_any_step"]
                cells.append(f"{pct(k / c['n'], 0)}% {ci_str(ci)} ({time_str(c['time'])} s, n={c['n']})")
        if any(c != "–" for c in cells):
            rows.append([ROW_NAMES[method]] + cells)
    for method in ("flat", "hierarchical"):
        rows.append([f"paper: {method} (DINO-WM features, GPU)"] + [f"{pct(PAPER[method].get(d), 0)}%" for d in ds])
    doc.h(2, title + ", planning s/episode")
    doc.table(header, rows)


def _paired_table(doc: Doc, chosen: dict, ds: list[int]) -> None:
    rows = []
    for a, b in PAIRS:
        for d in ds:
            pa, pb = chosen.get((a, d)), chosen.get((b, d))
            if isinstance(pa, dict) and isinstance(pb, dict):
                r = paired(pa["solved"], pb["solved"])
                rate_a, rate_b = (f"{100 * (r.both + k) / r.n:.0f}%" for k in (r.only_a, r.only_b))
                rows.append([ROW_NAMES[a], ROW_NAMES[b], d, r.n, rate_a, rate_b, r.only_a, r.only_b, r.both,
                             f"{r.p_value:.3g}"])
    if rows:
        doc.h(2, "Paired differences on shared test trials (strict success)")
        doc.p("Each pair of rows on the test trials both planned (the simulator rows plan the first 30, so a "
              "learned row is compared with them there): each row's success on those trials, trials only the "
              "first row solves, only the second, both; p: exact McNemar test (two-sided binomial of the "
              "discordant trials at 1/2).")
        doc.table(["row a", "row b", "d", "shared trials", "a on them", "b on them", "a only", "b only", "both", "p"],
                  rows)


def _seeds_table(doc: Doc, points: list[dict], seeds: list[int]) -> None:
    """Per training seed of the low and high level: flat and hierarchical, each chosen on that seed's
    validation points, and their paired difference on the shared test trials."""
    chosen = chosen_by_row([p for p in points if p["method"] in ("flat", "hierarchical")],
                           lambda p: (p["method"], p["d"], p["replicate"]), READ)
    cell = lambda c: (f"{pct(c['rate'], 0)}% {ci_str(c['ci'])}" if isinstance(c, dict)  # noqa: E731
                      else "–" if c is None else f"not chosen: {c}")
    rows = []
    for r in seeds:
        for d in sorted({d for (_, d, rr) in chosen if rr == r}):
            flat, hier = chosen.get(("flat", d, r)), chosen.get(("hierarchical", d, r))
            diff = "–"
            if isinstance(flat, dict) and isinstance(hier, dict):
                q = paired(hier["solved"], flat["solved"])
                diff = f"{q.only_a} / {q.only_b} of {q.n} (p = {q.p_value:.3g}){' — hierarchical ahead' * (q.only_a > q.only_b)}"
            rows.append([r, d, cell(flat), cell(hier), diff])
    doc.h(2, "Per training seed (strict success, test trials)")
    doc.p("The low and the high level trained again from other seeds (the `replicate` axis); each seed's rows "
          "chosen on its own validation points. Paired: test trials only hierarchical solves / only flat solves.")
    doc.table(["seed", "d", ROW_NAMES["flat"], ROW_NAMES["hierarchical"], "paired: hierarchical only / flat only"], rows)


def _selection_table(doc: Doc, points: list[dict], chosen: dict) -> None:
    rows = []
    for (method, d), c in sorted(chosen.items(), key=lambda kv: (kv[0][1], LADDER.index(kv[0][0]))):
        val = [p for p in points if p["split"] == VALIDATION and p["method"] == method and p["d"] == d]
        if len(val) < 2 and not isinstance(c, SelectionError):
            continue
        pick = None if isinstance(c, SelectionError) else c["config"]
        for p in sorted(val, key=lambda p: p["time"]):
            rows.append([ROW_NAMES[method], d, _config_label(p), f"{p['successes']}/{p['n']}", time_str(p["time"]),
                         "**chosen**" if p["config"] == pick else ""])
    if rows:
        doc.h(2, "Choices made on the validation trials")
        doc.table(["row", "d", "configuration", "validation success", "planning s/episode", ""], rows)


def _points_table(doc: Doc, points: list[dict]) -> None:
    doc.h(2, "Every point (validation and test)")
    doc.table(["row", "d", "trials", "configuration", "success", "95% CI", "any step", "planning s/episode", "host"],
              [[ROW_NAMES[p["method"]], p["d"], p["split"], _config_label(p), f"{p['successes']}/{p['n']}",
                ci_str(p["ci"]), f"{p['successes_any_step']}/{p['n']}", time_str(p["time"]), p["host"]]
               for p in sorted(points, key=lambda p: (p["split"], p["d"], LADDER.index(p["method"]), p["time"]))])


def _pareto(out_dir: Path, points: list[dict], profile: str, d: int) -> str:
    from hwm.analysis.plots import pareto_plot

    series: dict[str, list[dict]] = {}
    for p in points:
        series.setdefault(ROW_NAMES[p["method"]], []).append(
            {"time": p["time"], "rate": p["rate"], "ci": p["ci"], "label": _config_label(p)})
    name = f"pusht_pareto_d{d}.png"
    pareto_plot(series, out_dir / name, f"Push-T, d = {d} ({profile}, test trials)",
                "Each point is one configuration on the test trials; planning times on one CPU host.")
    return name


def _plan_picture(out_dir: Path, res: PushTSweepResults, n: int = 4) -> str:
    import matplotlib.pyplot as plt

    from hwm.pusht.env import WINDOW, t_shapes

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
