"""Push-T's analyses (the `pusht_analyses` stage): the macro-action dimension (and A_psi's code
without its LayerNorm) and model size — flat planners over larger low levels beside the
hierarchy, the paper's Push-T size table — over the models `make all` trained, plus each high
level's §5.2 error by horizon.

Every row is a test point on the main table's test trials, so rows are paired; each analysis
changes one model at one budget per d, the default rows read from `pusht_plan` at that budget
(`AnalysisBudgets`). The last section chooses the high level and the low level's width on the
validation trials (hwm.analysis.variants) and scores the choice on the test trials.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hwm.analysis.document import Doc
from hwm.analysis.selection import TEST, VALIDATION
from hwm.analysis.variants import Row, choice_section, paired_cells, size_section
from hwm.pusht.results import PushTSweepResults

# the paper's Push-T size table (d = 50 / 75): flat DINO-WM 44M and 98M, the hierarchy 94M
PAPER_SIZE = [("flat 44M", (55, 17)), ("flat 98M", (35, 15)), ("hierarchy 94M", (78, 61))]
DEFAULT_HL = ("hier", 4, "layernorm")


@dataclass
class AnalysisBudgets:
    """The budget keys every analysis row plans at (a subset: the high level's horizon follows d)."""
    hierarchical: dict = field(default_factory=lambda: {"hl_samples": 256, "samples": 128})
    flat: dict = field(default_factory=lambda: {"samples": 128, "horizon": 5})
    ds: tuple = (50, 75)


def _row(res: PushTSweepResults) -> Row:
    return Row({t.trial: bool(t.success) for t in res.trials}, float(np.mean([t.planning_time_s for t in res.trials])))


def _plain(prm: dict) -> bool:
    """A main-table configuration: the planned cost, the data's action box, the first training seed."""
    return (prm.get("keypoint_cost", "predictability") == "predictability" and prm.get("action_box", "data") == "data"
            and not prm.get("replicate"))


def collect(results: list[PushTSweepResults], budgets: AnalysisBudgets, default_hidden: int, split: str = TEST) -> dict:
    """One split's points: {("hier", macro_dim, code_norm, d) | ("flat", hidden, d) | (reference, d): Row}."""
    rows: dict[tuple, Row] = {}
    for res in results:
        prm = res.params
        if res.split != split or res.d not in budgets.ds:
            continue
        matches = lambda want: all(res.budget.get(k) == v for k, v in want.items())  # noqa: E731
        if res.method == "hierarchical" and _plain(prm):
            variant = prm.get("highlevel", "pusht_train_hwm") != "pusht_train_hwm"
            if variant or matches(budgets.hierarchical):
                key = ("hier", int(prm.get("macro_dim") or 4), prm.get("code_norm") or "layernorm") if variant else DEFAULT_HL
                rows[(*key, res.d)] = _row(res)
        elif res.method == "flat" and _plain(prm):
            variant = prm.get("lowlevel", "pusht_train_wm") != "pusht_train_wm"
            if variant or matches(budgets.flat):
                rows[("flat", int(prm.get("hidden") or default_hidden) if variant else default_hidden, res.d)] = _row(res)
        elif res.method == "flat" and prm.get("keypoint_cost") == "agent_only" and matches(budgets.flat):
            rows[("agent_only", res.d)] = _row(res)
        elif res.method in ("random", "oracle"):
            rows.setdefault((res.method, res.d), _row(res))
    return rows


def _name(config: tuple) -> str:
    if config[0] == "flat":
        return f"flat, predictor width {config[1]}"
    return f"hierarchical, {config[1]}-D macro-actions" + (", no LayerNorm" if config[2] == "none" else "")


def build_analyses(out_dir: Path, results: list[PushTSweepResults], hl_diags: list[dict], ll_diags: list[dict],
                   budgets: AnalysisBudgets, profile: str, provenance: dict) -> dict:
    """hl_diags / ll_diags: each high / low level's {"params", "default", "diagnostics"}. -> summary."""
    default_hidden = next((int(d["diagnostics"]["config"].get("hidden", 256)) for d in ll_diags
                           if d.get("default") and "config" in d["diagnostics"]), 256)
    rows = collect(results, budgets, default_hidden)
    val_rows = collect(results, budgets, default_hidden, VALIDATION)
    cols = [f"d = {d}" for d in sorted({k[-1] for k in rows})]
    doc = Doc()
    doc.h(1, f"Push-T analyses (profile {profile})")
    doc.p(f"Commit {provenance.get('commit', '?')}, built {provenance.get('built_utc', '?')}. Strict success on the "
          f"main table's test trials (tested where a chunk ends), 95% Clopper–Pearson; each analysis changes one model, "
          f"hierarchical rows at {budgets.hierarchical} (the high level's horizon as the main table's per d), flat rows "
          f"at {budgets.flat}; paired: trials only this row solves / only the default row solves (exact McNemar p).")
    doc.h(2, "Reference rows (main tables)")
    doc.table(["row"] + cols, [[label] + paired_cells(rows, (m,)) for m, label in
                               (("random", "chance (goal-blind cost)"), ("oracle", "simulator + state cost (ceiling)"),
                                ("agent_only", "learned, the agent's goal position only"))])
    hls = sorted({k[:-1] for k in rows if k[0] == "hier"}, key=str)
    doc.h(2, "Macro-action dimension, and A_psi's code without its LayerNorm")
    doc.table(["high level"] + cols, [[_name(k)] + paired_cells(rows, k, DEFAULT_HL) for k in hls])
    series = {}
    for d in sorted({k[-1] for k in rows}):
        pts = [(k[1], rows[(*k, d)]) for k in hls if k[2] == "layernorm" and (*k, d) in rows]
        if pts:
            series[f"d = {d}"] = (np.array([x for x, _ in pts]), np.array([100 * np.mean(list(r.solved.values())) for _, r in pts]))
    if series:
        from hwm.analysis.plots import line_plot  # matplotlib only when drawing: the stage module stays light
        line_plot(series, out_dir / "macro_dim.png", "Success vs macro-action dimension", "macro_dim", "success (%)",
                  "hierarchical planner, test trials")
        doc.img("macro_dim.png", "success vs macro-action dimension")
    _size_section(doc, rows, cols, hl_diags, ll_diags, default_hidden)
    _horizon_section(doc, hl_diags)
    chosen = choice_section(doc, rows, val_rows, cols, {"hier": DEFAULT_HL, "flat": ("flat", default_hidden)}, _name)
    (out_dir / "report.md").write_text(doc.markdown())
    (out_dir / "report.html").write_text(doc.html(out_dir, f"HWM Push-T analyses ({profile})"))
    summary = {"points": len(rows), "validation_points": len(val_rows), "chosen": chosen,
               "rows": {" ".join(map(str, k)): v.cell for k, v in rows.items()}}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def _params(diag: dict) -> int:
    return sum(int(v) for k, v in (diag.get("params") or {}).items() if k != "decoder")  # what planning runs


def _size_section(doc: Doc, rows: dict, cols: list[str], hl_diags: list[dict], ll_diags: list[dict],
                  default_hidden: int) -> None:
    sizes = {int(d["diagnostics"].get("config", {}).get("hidden", default_hidden)): _params(d["diagnostics"]) for d in ll_diags}
    hl = next((_params(d["diagnostics"]) for d in hl_diags if d.get("default")), 0)
    size_section(doc, rows, cols, sizes, hl, default_hidden, DEFAULT_HL,
                 "Push-T, d = 50 / 75: " + "; ".join(f"{n} {a} / {b}%" for n, (a, b) in PAPER_SIZE))


def _horizon_section(doc: Doc, hl_diags: list[dict]) -> None:
    """§5.2 for each high level: its block error at 1..4 s beside the low level's rollout."""
    rows = []
    for d in sorted(hl_diags, key=lambda d: (not d.get("default"), str(d["params"]))):
        v = d["diagnostics"].get("vs_low_level") or {}
        if v.get("env_steps"):
            key = ("hier", int(d["params"].get("macro_dim", 4)), d["params"].get("code_norm", "layernorm"))
            rows.append([_name(key), " / ".join(f"{x:.1f}" for x in v["high"]["block_units"]),
                         " / ".join(f"{x:.1f}" for x in v["low"]["block_units"])])
    if rows:
        doc.h(2, "§5.2: the block's error (table units) 1 / 2 / 3 / 4 s ahead, high level vs the low level's rollout")
        doc.table(["high level", "high level", "low level's rollout"], rows)
