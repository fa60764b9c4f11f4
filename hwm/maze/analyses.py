"""The paper's §5 analyses on the maze, built from stored results (the `maze_analyses` stage):
the high level's stride, its macro-action parameterisation (learned macro-actions vs the chunk's
primitive actions concatenated, §5.3), the macro-action dimension, model size (flat planners over
larger low levels beside the hierarchy), and §5.2's prediction error by horizon.

Every row is a test point on the main table's test trials, so rows are paired; each analysis
varies one thing at one budget, the default row read from the main sweep at that same budget
(`AnalysisBudgets`). The last section uses them: it chooses the high level (and the flat low
level's width) on the validation trials, through hwm.analysis.selection, and scores the choice on
the test trials.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hwm.analysis.document import Doc
from hwm.analysis.selection import TEST, VALIDATION
from hwm.analysis.variants import Row, choice_section, paired_cells, size_section
from hwm.maze.results import SweepResults

LONG_BANDS = ((9, 12), (13, 16))  # the paper's analyses report the long bands
# the paper's numbers (maze; Push-T where it has them): §5.3, the appendix's stride table, the size table
PAPER_STRIDE = {6: 50, 8: 55, 10: 77, 12: 78, 14: 75}  # success at D in [13, 16]
PAPER_PARAMETERISATION = {"concat": (52, 37), "macro": (95, 83)}  # [9,12] / [13,16]
PAPER_SIZE = [("flat 54k", (85, 63)), ("flat 178k", (82, 59)), ("hierarchy 182k", (95, 83))]


@dataclass
class AnalysisBudgets:
    """The budget every analysis row plans at, and the main sweep's default rows are read at."""
    hierarchical: dict = field(default_factory=lambda: {"samples": 64, "hl_samples": 512})
    flat: dict = field(default_factory=lambda: {"samples": 128, "horizon": 48})
    bands: tuple = LONG_BANDS


def _row(res: SweepResults) -> Row:
    return Row({t.trial: bool(t.success) for t in res.trials}, float(np.mean([t.planning_time_s for t in res.trials])))


def _matches(budget: dict, want: dict) -> bool:
    return all(budget.get(k) == v for k, v in want.items())


def collect(results: list[SweepResults], budgets: AnalysisBudgets, default_stride: int, default_hidden: int,
            split: str = TEST) -> dict:
    """One split's points by analysis: {("hier", stride, macro_dim, mode, band) | ("flat", hidden, band) |
    ("random" | "oracle" | "bfs", band): Row}. Default-model points count at the analysis budget only."""
    rows: dict[tuple, Row] = {}
    for res in results:
        band, prm = tuple(res.band), res.params
        if res.split != split or band not in budgets.bands:
            continue
        if res.method == "hierarchical":
            variant = prm.get("highlevel", "train_hwm") != "train_hwm"
            if variant or _matches(res.budget, budgets.hierarchical):
                stride = int(prm.get("stride") or default_stride) if variant else default_stride
                rows[("hier", stride, int(prm.get("macro_dim", 8)), prm.get("action_mode", "macro"), band)] = _row(res)
        elif res.method == "flat" and res.planner == "mppi":
            variant = prm.get("lowlevel", "train_pldm") != "train_pldm"
            if variant or _matches(res.budget, budgets.flat):
                rows[("flat", int(prm.get("pred_hidden") or default_hidden) if variant else default_hidden, band)] = _row(res)
        elif res.method in ("random", "oracle", "bfs"):
            rows.setdefault((res.method, band), _row(res))
    return rows


def build_analyses(out_dir: Path, results: list[SweepResults], hl_diags: list[dict], ll_diags: list[dict],
                   budgets: AnalysisBudgets, profile: str, provenance: dict) -> dict:
    """hl_diags: each high level's {"params", "diagnostics"}; ll_diags: each low level's. -> summary."""
    default_stride = next((int(d["params"].get("stride", 10)) for d in hl_diags if d.get("default")), 10)
    default_hidden = 128
    rows = collect(results, budgets, default_stride, default_hidden)
    val_rows = collect(results, budgets, default_stride, default_hidden, VALIDATION)
    doc = Doc()
    doc.h(1, f"Maze analyses (profile {profile})")
    doc.p(f"Commit {provenance.get('commit', '?')}, built {provenance.get('built_utc', '?')}. Strict success on the "
          f"main table's test trials, 95% Clopper–Pearson; each analysis changes one thing, hierarchical rows at "
          f"budget {budgets.hierarchical} (H_max scaled with the stride: stride × H_max stays the same), flat rows at "
          f"{budgets.flat}; paired: trials only this row solves / only the default row solves (exact McNemar p).")
    band_cols = [f"D ∈ [{a}, {b}]" for a, b in sorted({k[-1] for k in rows})]
    doc.h(2, "Reference rows (main sweep)")
    doc.table(["row"] + band_cols, [[name] + paired_cells(rows, (m,)) for m, name in
                                    (("random", "chance (goal-blind cost)"), ("oracle", "simulator, flat (ceiling)"),
                                     ("bfs", "BFS subgoals → learned low level (a perfect high level)"))])
    default = ("hier", default_stride, 8, "macro")
    _stride_section(doc, rows, default, band_cols)
    _parameterisation_section(doc, rows, default, band_cols, default_stride)
    _dimension_section(doc, rows, default, band_cols, default_stride, out_dir)
    _size_section(doc, rows, band_cols, hl_diags, ll_diags, default_hidden, default)
    _horizon_section(doc, hl_diags, out_dir)
    chosen = choice_section(doc, rows, val_rows, band_cols, {"hier": default, "flat": ("flat", default_hidden)}, _name,
                            "The issue's target for the chosen high level at `small`: ≥ 90% on D ∈ [9, 12] and ≥ 75% on [13, 16].")
    (out_dir / "report.md").write_text(doc.markdown())
    (out_dir / "report.html").write_text(doc.html(out_dir, f"HWM maze analyses ({profile})"))
    summary = {"points": len(rows), "validation_points": len(val_rows), "chosen": chosen,
               "rows": {" ".join(map(str, k)): v.cell for k, v in rows.items()}}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def _stride_section(doc: Doc, rows: dict, default: tuple, band_cols: list[str]) -> None:
    strides = sorted({k[1] for k in rows if k[0] == "hier" and k[2:4] == (8, "macro")})
    doc.h(2, "High-level stride (env steps per macro-step)")
    doc.table(["stride"] + band_cols + ["paper, D ∈ [13, 16]"],
              [[s] + paired_cells(rows, ("hier", s, 8, "macro"), default) + [f"{PAPER_STRIDE[s]}%" if s in PAPER_STRIDE else "–"]
               for s in strides])


def _parameterisation_section(doc: Doc, rows: dict, default: tuple, band_cols: list[str], stride: int) -> None:
    doc.h(2, "Macro-action parameterisation (§5.3)")
    doc.table(["high level's action"] + band_cols + ["paper [9,12] / [13,16]"], [
        ["learned macro-action (A_psi, 8-D)"] + paired_cells(rows, default) + ["%d / %d%%" % PAPER_PARAMETERISATION["macro"]],
        ["the chunk's primitive actions, concatenated"] + paired_cells(rows, ("hier", stride, 8, "concat"), default)
        + ["%d / %d%%" % PAPER_PARAMETERISATION["concat"]]])


def _dimension_section(doc: Doc, rows: dict, default: tuple, band_cols: list[str], stride: int, out_dir: Path) -> None:
    dims = sorted({k[2] for k in rows if k[0] == "hier" and k[1] == stride and k[3] == "macro"})
    doc.h(2, "Macro-action dimension")
    doc.table(["macro_dim"] + band_cols, [[d] + paired_cells(rows, ("hier", stride, d, "macro"), default) for d in dims])
    series = {}
    for band in sorted({k[-1] for k in rows}):
        pts = [(d, rows[("hier", stride, d, "macro", band)]) for d in dims if ("hier", stride, d, "macro", band) in rows]
        if pts:
            series[f"D ∈ [{band[0]}, {band[1]}]"] = (np.array([d for d, _ in pts]),
                                                     np.array([100 * np.mean(list(r.solved.values())) for _, r in pts]))
    if series:
        from hwm.analysis.plots import line_plot  # matplotlib only when drawing: the stage module stays light
        line_plot(series, out_dir / "macro_dim.png", "Success vs macro-action dimension", "macro_dim", "success (%)",
                  "hierarchical planner, test trials")
        doc.img("macro_dim.png", "success vs macro-action dimension")


def _size_section(doc: Doc, rows: dict, band_cols: list[str], hl_diags: list[dict], ll_diags: list[dict],
                  default_hidden: int, default: tuple) -> None:
    sizes = {}  # predictor width -> the low level's parameter count
    for d in ll_diags:
        n = d["diagnostics"].get("params") or {}
        sizes[int(d["params"].get("pred_hidden") or default_hidden)] = int(n.get("encoder", 0)) + int(n.get("predictor", 0))
    hl_params = next((int(d["diagnostics"].get("params", 0)) for d in hl_diags if d.get("default")), 0)
    size_section(doc, rows, band_cols, sizes, hl_params, default_hidden, default,
                 "maze, D ∈ [9, 12] / [13, 16]: " + "; ".join(f"{n} {a} / {b}%" for n, (a, b) in PAPER_SIZE))


def _horizon_section(doc: Doc, hl_diags: list[dict], out_dir: Path) -> None:
    """§5.2: each high level's error to the frame m·stride ahead vs the low level's own rollout."""
    doc.h(2, "§5.2: prediction error by horizon, high level vs the low level's rollout")
    rows, series, low = [], {}, {}
    for d in sorted(hl_diags, key=lambda d: (not d.get("default"), int(d["params"].get("stride", 10)))):
        v = d["diagnostics"].get("highlevel_vs_lowlevel") or {}
        if not v.get("horizon"):
            continue
        name = _hl_name(d["params"])
        rows.append([name, v.get("crossover_horizon") or "never", " / ".join(f"{x:.3g}" for x in v["highlevel_err"]),
                     " / ".join(f"{x:.3g}" for x in v["lowlevel_err"])])
        low.update(zip(v["horizon"], v["lowlevel_err"]))  # one low level: its rollout at every high level's horizons
        if d["params"].get("action_mode", "macro") == "macro" and int(d["params"].get("macro_dim", 8)) == 8:
            series[f"high level, {name}"] = (np.array(v["horizon"]), np.array(v["highlevel_err"]))
    if not rows:
        doc.p("No high level's diagnostics stored yet.")
        return
    doc.table(["high level", "crossover (env steps)", "its error at m·stride, m = 1…", "low level's rollout there"], rows)
    series["low level's rollout"] = (np.array(sorted(low)), np.array([low[h] for h in sorted(low)]))
    from hwm.analysis.plots import line_plot  # matplotlib only when drawing: the stage module stays light
    line_plot(series, out_dir / "horizon.png", "Error to the frame ahead", "env steps ahead", "latent error",
              "held-out windows; macro-actions from the true chunks", dashed=[k for k in series if k.startswith("high")])
    doc.img("horizon.png", "prediction error by horizon")
    doc.p("The paper: the low level is better up to about 1 s, the high level from about 1.5 s on.")


def _hl_name(params: dict[str, Any]) -> str:
    return (f"stride {params.get('stride', 10)}, {params.get('action_mode', 'macro')}"
            + (f" {params.get('macro_dim', 8)}-D" if params.get("action_mode", "macro") == "macro" else ""))



def _name(config: tuple) -> str:
    if config[0] == "flat":
        return f"flat, predictor width {config[1]}"
    _, stride, dim, mode = config
    return f"hierarchical, stride {stride}, " + (f"{dim}-D macro-actions" if mode == "macro" else "concatenated actions")
