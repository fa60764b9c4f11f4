"""Analysis rows: one model changed at a time, each a row of test points over a few columns (the
maze's distance bands, Push-T's d), paired with the default model's row, and the model the
analyses choose on validation trials (hwm.analysis.selection), scored on test trials. Knows no family:
a row key is a tuple whose first item is its kind ("hier", "flat", ...) and whose last is its column.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from hwm.analysis.document import Doc
from hwm.analysis.selection import TEST, VALIDATION, Reading, SelectionError, choose
from hwm.analysis.stats import clopper_pearson, paired


@dataclass
class Row:
    solved: dict[int, bool]  # trial id -> strict success
    planning_s: float

    @property
    def cell(self) -> str:
        n, k = len(self.solved), sum(self.solved.values())
        lo, hi = clopper_pearson(k, n)
        return f"{100 * k / n:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}] (n={n})"


def paired_cells(rows: dict, key: tuple, ref_key: tuple | None = None) -> list[str]:
    """One cell per column: the row's success, and against the reference row its paired difference."""
    out = []
    for col in sorted({k[-1] for k in rows}):
        r = rows.get((*key, col))
        if r is None:
            out.append("–")
            continue
        ref = rows.get((*ref_key, col)) if ref_key else None
        if ref is None or ref_key == key:
            out.append(r.cell)
            continue
        q = paired(r.solved, ref.solved)
        out.append(f"{r.cell}; +{q.only_a} / −{q.only_b} vs default, p = {q.p_value:.2g}")
    return out


def size_section(doc: Doc, rows: dict, cols: list[str], sizes: dict[int, int], hl_params: int, default_hidden: int,
                 default_hier: tuple, paper: str) -> None:
    """Model size: the flat rows over low levels of each predictor width (sizes: width -> parameters),
    paired with the default width's, beside the hierarchy (the default low level + its high level)."""
    doc.h(2, "Model size: flat planners over larger low levels vs the hierarchy")
    table = [[f"flat, predictor width {h} ({sizes.get(h, 0) / 1e3:.0f}k params)"]
             + paired_cells(rows, ("flat", h), ("flat", default_hidden)) for h in sorted({k[1] for k in rows if k[0] == "flat"})]
    table.append([f"hierarchical ({(sizes.get(default_hidden, 0) + hl_params) / 1e3:.0f}k params: low + high level)"]
                 + paired_cells(rows, default_hier))
    doc.table(["model"] + cols, table)
    vs = []  # the hierarchy against each flat row, column by column (the same test trials)
    for h in sorted({k[1] for k in rows if k[0] == "flat"}):
        cells = []
        for c, name in zip(sorted({k[-1] for k in rows}), cols):
            hier, flat = rows.get((*default_hier, c)), rows.get(("flat", h, c))
            if hier and flat:
                q = paired(hier.solved, flat.solved)
                cells.append(f"{name}: +{q.only_a} / −{q.only_b}, p = {q.p_value:.2g}")
        if cells:
            vs.append(f"hierarchy vs flat width {h}: " + "; ".join(cells))
    doc.p(f"Paper ({paper}). Paired differences of the flat rows are against the default flat row"
          + (". " + ". ".join(vs) + "." if vs else "."))


@dataclass(frozen=True)
class Variant:
    """One model over every column of one split: what the choice compares."""
    split: str
    config: tuple  # the row key without its column
    solved: int
    n: int
    planning_s: float


def variants(rows: dict, split: str, kind: str) -> list[Variant]:
    """The `kind` rows that have every column, summed over the columns."""
    cols = sorted({k[-1] for k in rows})
    out = []
    for config in sorted({k[:-1] for k in rows if k[0] == kind}, key=str):
        got = [rows.get((*config, c)) for c in cols]
        if all(got):
            out.append(Variant(split, config, sum(sum(r.solved.values()) for r in got), sum(len(r.solved) for r in got),
                               float(np.mean([r.planning_s for r in got]))))
    return out


READ = Reading(split=lambda v: v.split, config=lambda v: v.config, rate=lambda v: v.solved / max(1, v.n),
               time=lambda v: v.planning_s)


def choice_section(doc: Doc, rows: dict, val_rows: dict, col_names: list[str], defaults: dict[str, tuple],
                   name: Callable[[tuple], str], target: str = "") -> dict:
    """The analyses used: per kind (defaults: kind -> its default row key), the model with the most
    validation successes over the columns, every candidate's test row paired with the default's.
    -> {kind: the chosen model's name}; a choice that cannot be made is a line saying why."""
    doc.h(2, "The analyses used: models chosen on validation trials, scored on test trials")
    chosen, table = {}, []
    for kind, default in defaults.items():
        test, val = variants(rows, TEST, kind), variants(val_rows, VALIDATION, kind)
        if not test:
            continue
        try:
            pick = choose(test, val, READ, f"the {kind} model")
        except SelectionError as e:
            doc.p(str(e))
            continue
        chosen[kind] = name(pick.config)
        for v in test:
            vv = next((x for x in val if x.config == v.config), None)
            table.append([name(v.config), "**chosen**" if v.config == pick.config else "",
                          f"{vv.solved} / {vv.n}" if vv else "–"] + paired_cells(rows, v.config, default))
    if table:
        doc.table(["model", "", "validation, all columns"] + col_names, table)
        doc.p("Ties go to the faster planner." + (f" {target}" if target else ""))
    return chosen
