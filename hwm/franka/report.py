"""The Franka report: success per task family and per configuration beside the paper's §4.1.

Input: the `hwm-franka-results/1` documents of the sweep (the simulator's rows, chance) and of
`franka_plan` (the learned low level's rows). A row
(method × family) with several planner configurations is read at the test point of the one that
did best on validation trials (hwm.analysis.selection); the tables show test trials only, with
95% Clopper-Pearson intervals, the chance row first and the simulator's ceiling beside the rest.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hwm.analysis.document import Doc
from hwm.analysis.selection import Reading, choose
from hwm.analysis.stats import paired, success_stats

# method -> (row label, the paper's pick-and-place and drawer figures (Tables 1 and 6), or None)
PLACE_RADIUS_M = 0.03  # hwm.franka.env.EnvParams.place_radius (a test holds them equal; the report stays mujoco-free)
ROWS = {
    "random": ("chance (goal-blind CEM)", None),
    "oracle": ("simulator, flat", ("0 / 0%", "30%")),
    "oracle_subgoals": ("simulator + manual subgoals (ceiling)", ("80 / 80%", "–")),
    "flat": ("learned low level, flat", ("0 / 0%", "30%")),
    "subgoals": ("learned low level + manual subgoals", ("80 / 80%", "–")),
    "hierarchical": ("learned, hierarchical (HWM)", ("70 / 60%", "70%")),
    "hierarchical_delta": ("learned, hierarchical, delta-pose high level (baseline)", None),
}
COLUMNS = (("pick_place", "pick-and-place"), ("drawer_at_handle", "drawer, from the handle (greedy)"),
           ("drawer_from_home", "drawer, from home (non-greedy)"))
def config_of(doc: dict) -> str:
    """A row's configuration: its CEM budget, and for a subgoal row how long a subgoal may take."""
    sub = {"subgoal_steps": doc["params"].get("subgoal_steps")} if doc["method"].endswith("subgoals") else {}
    return json.dumps({**doc["budget"], **sub}, sort_keys=True)


READ = Reading(split=lambda d: d["split"], config=config_of,
               rate=lambda d: sum(r["success"] for r in d["trials"]) / max(1, len(d["trials"])),
               time=lambda d: sum(r["planning_time_s"] for r in d["trials"]) / max(1, len(d["trials"])))


def family_of(doc: dict) -> str:
    return doc["params"]["family"]


def row_of(doc: dict) -> str:
    """The table row a document belongs to: its method, the delta-pose high level apart."""
    return "hierarchical_delta" if doc["params"].get("action_mode") == "delta" else doc["method"]


def chosen_rows(docs: list[dict]) -> dict[str, list[dict]]:
    """row -> its chosen test documents (one per task family)."""
    rows: dict[str, list[dict]] = {}
    for method in dict.fromkeys(row_of(d) for d in docs):
        for family in dict.fromkeys(family_of(d) for d in docs if row_of(d) == method):
            mine = [d for d in docs if row_of(d) == method and family_of(d) == family]
            tests = [d for d in mine if d["split"] == "test"]
            if tests:
                rows.setdefault(method, []).append(choose(tests, [d for d in mine if d["split"] == "validation"], READ,
                                                          f"{method} on {family}"))
    return rows


def cell(records: list[dict]) -> str:
    if not records:
        return "–"
    s = success_stats([r["success"] for r in records])
    return f"{s.successes}/{s.n} ({100 * s.success_rate:.0f}%, [{100 * s.ci95[0]:.0f}, {100 * s.ci95[1]:.0f}])"


def trial_outcomes(docs: list[dict]) -> dict[tuple, bool]:
    return {(r["task"], r["trial_seed"]): r["success"] for d in docs for r in d["trials"]}


# the paper's action-alignment table (appendix, Franka): mean ± SE of cosine and ℓ1
PAPER_ALIGNMENT = {"hierarchical_delta": "0.80 ± 0.02 / 0.088 ± 0.005", "hierarchical": "0.88 ± 0.03 / 0.080 ± 0.002"}
ALIGNMENT_ROWS = {"flat": "learned low level, flat (toward the goal)",
                  "hierarchical": "hierarchical, learned macro-actions (HWM)",
                  "hierarchical_delta": "hierarchical, delta-pose high level",
                  "subgoal_reference": "reference: the low level toward the true grasp point"}


def build_franka_report(out_dir: Path, docs: list[dict], profile: str, provenance: dict, trials=None,
                        aligned: dict | None = None, encoder: dict | None = None) -> dict:
    """trials: the test trials (hwm.franka.tasks.FrankaTrial) the rows planned, for the picture of
    where each row left the cube; aligned: franka_alignment's summary (the action-alignment table);
    encoder: franka_train_wm's diagnostics (does its encoder see the cube: the learned rows need it)."""
    rows = chosen_rows(docs)
    doc = Doc()
    doc.h(1, f"Franka in simulation (paper §4.1), profile `{profile}`")
    doc.p("Strict success on test trials (tested where an executed chunk ends), 95% Clopper-Pearson intervals. "
          "Pick-and-place: the cube released on the table within 3 cm of the goal's; drawer: open past 12 cm / "
          "closed under 2 cm. Rows with several planner configurations show the one chosen on validation trials.")
    header = ["row"] + [name for _, name in COLUMNS] + ["lenient (any step)", "planning s / trial", "paper P&P cup / box", "paper drawer"]
    table = []
    for method, (label, paper) in ROWS.items():
        if method not in rows:
            continue
        recs = [r for d in rows[method] for r in d["trials"]]
        table.append([label] + [cell([r for r in recs if r["config"] == c]) for c, _ in COLUMNS]
                     + [f"{sum(r['success_any_step'] for r in recs)}/{len(recs)}",
                        f"{sum(r['planning_time_s'] for r in recs) / max(1, len(recs)):.1f}"]
                     + (list(paper) if paper else ["–", "–"]))
    doc.table(header, table)
    doc.h(2, "Per configuration (successes / trials)")
    configs = list(dict.fromkeys((r["task"], r["config"]) for ds in rows.values() for d in ds for r in d["trials"]))
    present = [m for m in ROWS if m in rows]
    per = [[task] + [_count([r for d in rows[m] for r in d["trials"] if r["task"] == task]) for m in present]
           for task, _ in configs]
    doc.table(["configuration"] + [ROWS[m][0] for m in present], per)
    doc.items(_claims(rows) + _near_misses(rows))
    if any(d["split"] == "test" for d in docs):
        name = _pareto(out_dir, docs, profile)
        doc.img(name, "Pick-and-place success vs planning time per episode: every test point of every row (its frontier "
                      "drawn), one CPU; dashed: the paper's flat and manual-subgoal rows (a real robot, a GPU)")
    if encoder:
        _encoder_section(doc, encoder)
    if aligned:
        doc.h(2, "Action alignment to the expert (the paper's offline test)")
        doc.p("From each pick-and-place test trial's start, each planner's first plan toward the goal, its primitive "
              "actions summed, against the expert's delta pose to the grasp point: cosine similarity (higher: the plan "
              "heads for the cube first) and ℓ1 in metres (the low level plans 2 actions, so its sum is short of the "
              "expert's whole displacement); mean ± standard error over trials × plan seeds.")
        doc.table(["planner", "cosine", "ℓ1 (m)", "plans", "paper: cosine / ℓ1"],
                  [[label, f"{aligned[k]['cos']:.2f} ± {aligned[k]['cos_se']:.2f}",
                    f"{aligned[k]['l1']:.3f} ± {aligned[k]['l1_se']:.3f}", str(aligned[k]["n"]), PAPER_ALIGNMENT.get(k, "–")]
                   for k, label in ALIGNMENT_ROWS.items() if k in aligned])
    if trials:
        name = outcomes_figure(out_dir, rows, trials, profile)
        doc.img(name, "Pick-and-place test trials from above: the cube's start (grey square), the manual subgoals' cube "
                      "positions (grey dots), the goal (green square, the 3 cm success radius), and where each row left the "
                      "cube (filled: success)")
    doc.h(2, "Provenance")
    doc.items([f"{k}: {v}" for k, v in provenance.items()])
    (out_dir / "report.md").write_text(doc.markdown())
    (out_dir / "report.html").write_text(doc.html(out_dir, "hwm Franka report"))
    summary = {"profile": profile, "alignment": aligned or {}, "rows": {m: {c: _rate([r for d in ds for r in d["trials"] if r["config"] == c])
                                                for c, _ in COLUMNS} for m, ds in rows.items()},
               "points": [{"method": d["method"], "family": family_of(d), "split": d["split"], "budget": d["budget"],
                           "successes": sum(r["success"] for r in d["trials"]), "n": len(d["trials"])} for d in docs]}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def _encoder_section(doc: Doc, diag: dict) -> None:
    probe, restarts = diag.get("probe", {}), diag.get("encoder_restarts", {})
    doc.h(2, "Does the learned encoder see the cube?")
    text = (f"A linear read-out of the cube's position from the low level's keypoints is {100 * probe.get('cube_m', float('nan')):.1f} cm "
            f"off on held-out play (predicting the mean: {100 * probe.get('cube_mean_m', float('nan')):.1f} cm); the drawer's "
            f"opening {100 * probe.get('drawer_m', float('nan')):.1f} cm (mean: {100 * probe.get('drawer_mean_m', float('nan')):.1f} cm). "
            "A training whose read-out is near the mean's error planned no pick-and-place trial (docs/experiments.md).")
    if restarts.get("scores_cube_m"):
        text += (" Encoder restarts, each one's read-out after its trial steps: "
                 + ", ".join(f"{100 * v:.1f} cm" for v in restarts["scores_cube_m"]) + f"; candidate {restarts['chosen']} went on.")
    doc.p(text)


def _pareto(out_dir: Path, docs: list[dict], profile: str) -> str:
    from hwm.analysis.plots import pareto_plot

    series: dict[str, list[dict]] = {}
    for d in docs:
        recs = [r for r in d["trials"] if r["config"] == "pick_place"]
        if d["split"] != "test" or not recs:
            continue
        s = success_stats([r["success"] for r in recs])
        series.setdefault(row_of(d), []).append({"time": READ.time(d), "rate": s.success_rate, "ci": s.ci95,
                                                   "label": ",".join(f"{k}{v}" for k, v in sorted(d["budget"].items()))})
    name = "pareto_pick_place.png"
    pareto_plot(series, out_dir / name, f"Franka pick-and-place ({profile}, test trials)",
                "success vs planning time", paper_success={"oracle": 0.0, "oracle_subgoals": 0.8, "flat": 0.0, "subgoals": 0.8, "hierarchical": 0.65},
                labels={m: ROWS[m][0] for m in series},
                short_names={"oracle": "sim flat", "oracle_subgoals": "sim subgoals", "flat": "flat", "subgoals": "subgoals", "hierarchical": "HWM", "hierarchical_delta": "delta pose"})
    return name


def _count(records: list[dict]) -> str:
    return f"{sum(r['success'] for r in records)}/{len(records)}" if records else "–"


def _rate(records: list[dict]) -> float | None:
    return sum(r["success"] for r in records) / len(records) if records else None


def _near_misses(rows: dict[str, list[dict]]) -> list[str]:
    """Pick-and-place trials that left the cube inside the success radius unplaced (still held, or not
    resting): where a row loses the last phase rather than the carry."""
    out = []
    for method, ds in rows.items():
        recs = [r for d in ds for r in d["trials"] if r["config"] == "pick_place" and not r["success"]]
        near = sorted(r["final_distance"] for r in recs if r["final_distance"] < PLACE_RADIUS_M)
        if near:
            out.append(f"{ROWS[method][0]}: {len(near)} pick-and-place trials ended with the cube within "
                       f"{100 * PLACE_RADIUS_M:.0f} cm of the goal but not placed ("
                       + ", ".join(f"{100 * x:.1f}" for x in near) + " cm; still held or not resting)")
    return out


def _claims(rows: dict[str, list[dict]]) -> list[str]:
    """Paired differences on the trials two rows share (McNemar): the ceiling against flat."""
    out = []
    for a_row, b_row in (("oracle_subgoals", "oracle"), ("subgoals", "flat"), ("hierarchical", "flat"),
                         ("hierarchical", "hierarchical_delta"), ("subgoals", "hierarchical"),
                         ("oracle_subgoals", "subgoals")):
        if a_row in rows and b_row in rows:
            pp = paired(trial_outcomes(rows[a_row]), trial_outcomes(rows[b_row]))
            out.append(f"{ROWS[a_row][0]} vs {ROWS[b_row][0]}, paired on {pp.n} trials: {pp.only_a} solved by the "
                       f"first only, {pp.only_b} by the second only (McNemar p = {pp.p_value:.3g})")
    return out


def outcomes_figure(out_dir: Path, rows: dict[str, list[dict]], trials, profile: str) -> str:
    """One panel per pick-and-place test trial (its configuration's first ones): start, goal and
    each row's final cube position, seen from above (x forward, y left; metres)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [t for t in trials if t.kind == "pick_place"][:10]
    final = {(r["task"], r["trial_seed"], m): r for m, ds in rows.items() for d in ds for r in d["trials"]}
    present = [m for m in ROWS if m in rows and m != "random"]
    fig, axes = plt.subplots(2, 5, figsize=(15, 6.4), squeeze=False)
    for ax, t in zip(axes.flat, shown):
        start, goal = np.asarray(t.start_qpos)[9:11], np.asarray(t.goal_qpos)[9:11]
        via = np.asarray(t.via_qpos, dtype=float).reshape(-1, 18)[:, 9:11]
        ax.plot(-via[:, 1], via[:, 0], ".", color="0.6")
        ax.plot(-start[1], start[0], "s", color="0.5", ms=9)
        ax.add_patch(plt.Circle((-goal[1], goal[0]), 0.03, color="tab:green", alpha=0.3))
        for i, m in enumerate(present):
            r = final.get((t.task, t.seed, m))
            if r:
                x, y = r["final_cube_xyz"][:2]
                ax.plot(-y, x, "o" if r["success"] else "x", color=f"C{i}", mfc=f"C{i}" if r["success"] else "none",
                        label=ROWS[m][0])
        ax.set_title(f"{t.task} (seed {t.seed})", fontsize=9)
        ax.set_xlim(-0.4, 0.4)
        ax.set_ylim(0.22, 0.72)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(shown):]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=9)
    fig.suptitle(f"Franka pick-and-place ({profile}): where each row left the cube (−y right, x up)")
    fig.tight_layout(rect=(0, 0.06, 1, 0.96))
    name = "outcomes_pick_place.png"
    fig.savefig(out_dir / name, dpi=90)
    plt.close(fig)
    return name
