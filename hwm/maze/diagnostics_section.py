"""The report's "Model diagnostics" section: training curves and what the training stages measured
(``diagnostics.json`` of train_pldm and train_hwm, under the names ``hwm.maze.diagnostics`` writes)."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from hwm.analysis import plots
from hwm.maze.artifacts import TrainingRecord
from hwm.analysis.document import Doc
from hwm.analysis.labels import low_level_model
from hwm.maze.env import SUCCESS_RADIUS  # world units; maze_size_scaling = 1, so also cells

_NOT_LOSS_CURVES = {"step", "lr", "step_s"}  # metrics.npz arrays that are not loss terms
# The curves of diagnostics.json as hwm.maze.diagnostics writes them: block -> its x key and its curves' keys
CURVES = {
    "cost_vs_distance": ("d", ("cost",)),
    "prediction": ("horizon", ("model_err", "copy_err")),
    "highlevel_vs_lowlevel": ("horizon", ("highlevel_err", "lowlevel_err", "copy_err")),
}
CURVE_LABELS = {"cost": "mean cost", "model_err": "low-level rollout", "lowlevel_err": "low-level rollout",
                "highlevel_err": "high-level steps", "copy_err": "no-change baseline"}


def curves(diagnostics: dict[str, Any], block: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The named block's curves, {y key: (x, y)} in the file's order; {} when the block is absent.
    A curve of another length than x, or with no finite value, is left out; its non-finite values
    (NaN where no pair of states was that far apart) stay, and are drawn as gaps."""
    x_key, y_keys = CURVES[block]
    d = diagnostics.get(block)
    if not isinstance(d, dict) or not isinstance(d.get(x_key), list):
        return {}
    x = np.asarray(d[x_key], float)
    return {k: (x, np.asarray(v, float)) for k, v in d.items()
            if k in y_keys and isinstance(v, list) and len(v) == len(x) and all(_is_float(e) for e in v)
            and any(_is_number(e) for e in v)}


def lookup(d: dict[str, Any], path: str) -> Any:
    """The value at a dotted path of diagnostics.json (``"prober.test_err_cells"``), else None."""
    v: Any = d
    for part in path.split("."):
        v = v.get(part) if isinstance(v, dict) else None
    return v


def diagnostics_section(doc: Doc, out_dir: Path, trainings: dict[str, TrainingRecord | None], commit: str,
                        profile: str) -> None:
    doc.h(2, "Model diagnostics")
    present = {lvl: r for lvl, r in trainings.items() if r is not None}
    names = level_names(present["low"].diagnostics if "low" in present else None)
    for lvl in ("low", "high"):
        if lvl not in present:
            doc.p(f"No {names[lvl]} artifact among the inputs: its diagnostics are missing.")
        elif present[lvl].missing:
            doc.p(f"{names[lvl]} `{present[lvl].key[:12]}`: missing or unreadable "
                  + ", ".join(f"`{m}`" for m in present[lvl].missing) + ".")
    keys = ", ".join(f"{lvl} `{r.key[:12]}`" for lvl, r in present.items())
    foot = f"Artifacts: {', '.join(f'{lvl} {r.key[:12]}' for lvl, r in present.items())}; profile {profile}, commit {commit[:12]}."
    low = present["low"].diagnostics if "low" in present else {}
    high = present["high"].diagnostics if "high" in present else {}
    _training_curves(doc, out_dir, present, names, keys, foot)
    _prober_error(doc, out_dir, low, high, keys, foot)
    _cost_vs_distance(doc, out_dir, low, high, keys, foot)
    _prediction_error(doc, out_dir, low, high, "high" in present, keys, foot)
    _action_discrimination(doc, low)
    scalars = [[names.get(lvl, lvl), f"`{k}`", _fmt_scalar(v)] for lvl, r in present.items()
               for k, v in _flat_scalars(r.diagnostics)]
    if scalars:
        doc.h(3, "Scalar diagnostics")
        doc.table(["level", "name", "value"], scalars)


def level_names(low_diagnostics: dict[str, Any] | None) -> dict[str, str]:
    """Each level's name, the low level's from the model kind its artifact records (`small` trains the
    keypoint model, not the paper's PLDM)."""
    return {"low": f"low level ({low_level_model(low_diagnostics)}, train_pldm)", "high": "high level (HWM, train_hwm)"}


def _training_curves(doc: Doc, out_dir: Path, present: dict[str, TrainingRecord], names: dict[str, str], keys: str,
                     foot: str) -> None:
    doc.h(3, "Training curves")
    levels = {names.get(lvl, lvl): {k: v for k, v in r.metrics.items() if k not in _NOT_LOSS_CURVES or k == "step"}
              for lvl, r in present.items() if r.metrics}
    if levels:
        plots.training_curves(levels, out_dir / "training_curves.png", foot)
        doc.img("training_curves.png", f"Training losses of both levels: total loss and each term (artifacts {keys}).")
    else:
        doc.p("No `metrics.npz` in the inputs: no training curves.")


def _prober_error(doc: Doc, out_dir: Path, low: dict, high: dict, keys: str, foot: str) -> None:
    doc.h(3, "Prober error")
    prober = {}
    for lvl, d in (("low", low), ("high", high)):
        for split in ("test", "train"):
            v = lookup(d, f"prober.{split}_err_cells")
            if _is_number(v):
                prober[f"{lvl} level: {split}"] = float(v)
    if prober:
        plots.bar_plot(prober, out_dir / "prober_error.png", "Position prober (latent → agent position): error",
                       "mean position error [cells]", foot,
                       reference=(SUCCESS_RADIUS, f"success radius ({SUCCESS_RADIUS} cells)"))
        doc.img("prober_error.png", f"Prober error on held-out probe episodes (test) and its training split "
                                    f"(artifacts {keys}); the dashed line is the success radius: subgoals decoded "
                                    "with a larger error would be drawn in the wrong place.")
    else:
        doc.p("No prober error (`prober.test_err_cells`) in any diagnostics.json.")


def _cost_vs_distance(doc: Doc, out_dir: Path, low: dict, high: dict, keys: str, foot: str) -> None:
    doc.h(3, "Latent cost vs distance")
    cost = {}
    for lvl, d in (("low", low), ("high", high)):
        for k, v in curves(d, "cost_vs_distance").items():
            cost[_series_name(lvl, k)] = v
    if not cost:
        present = any(isinstance(d.get("cost_vs_distance"), dict) for d in (low, high))
        doc.p("`cost_vs_distance` is in diagnostics.json but has no finite cost at any distance (no pairs of "
              "probe states that far apart; its scalars are in the table below)." if present else
              "No `cost_vs_distance` in any diagnostics.json.")
        return
    random_cost = lookup(low, "cost_vs_distance.cost_random")
    plots.line_plot(cost, out_dir / "cost_vs_distance.png", "Mean latent cost between states d cells apart",
                    "grid (BFS) distance d [cells]", "mean latent cost", foot,
                    dashed=[k for k in cost if k.startswith("[train_hwm]")],
                    hline=(float(random_cost), "random pairs, same layout") if _is_number(random_cost) else None)
    doc.img("cost_vs_distance.png", "The planner's cost must grow with distance over the distances it needs "
                                    f"(artifacts {keys}).")
    undefined = sorted({int(d) for ds, ys in cost.values() for d, y in zip(ds, ys) if not math.isfinite(y)})
    if undefined:
        doc.p(f"No cost at d = {_ranges(undefined)} cells: no pairs of probe states that far apart (a gap in the curve).")


def _ranges(values: list[int]) -> str:
    """[4, 5, 6, 8] -> "4–6, 8"."""
    runs: list[list[int]] = []
    for v in values:
        if runs and v == runs[-1][-1] + 1:
            runs[-1].append(v)
        else:
            runs.append([v])
    return ", ".join(f"{r[0]}–{r[-1]}" if len(r) > 1 else str(r[0]) for r in runs)


def _prediction_error(doc: Doc, out_dir: Path, low: dict, high: dict, high_present: bool, keys: str,
                      foot: str) -> None:
    doc.h(3, "Prediction error vs horizon: low level vs high level")
    err = {}
    for lvl, d, block in (("low", low, "prediction"), ("high", high, "highlevel_vs_lowlevel")):
        for k, v in curves(d, block).items():
            err[_series_name(lvl, k)] = v
    crossover = lookup(high, "highlevel_vs_lowlevel.crossover_horizon")
    if not err:
        doc.p("No prediction-error curves (`prediction` / `highlevel_vs_lowlevel`) in any diagnostics.json.")
        return
    plots.line_plot(err, out_dir / "pred_error_vs_horizon.png", "Latent prediction error vs horizon",
                    "prediction horizon [environment steps]", "latent prediction error (planner cost)", foot,
                    vline=(float(crossover), f"crossover horizon = {crossover:g}") if _is_number(crossover) else None,
                    dashed=[k for k in err if k.startswith("[train_hwm]")])
    doc.img("pred_error_vs_horizon.png", "Error to the true future latent: low-level autoregressive rollouts "
                                         "vs high-level steps (one per stride) and the no-change baseline; solid: "
                                         "train_pldm's diagnostics, dashed: train_hwm's "
                                         f"(artifacts {keys}).")
    if high_present and not _is_number(crossover):
        doc.p("Crossover horizon: none recorded (the high level was not more accurate than the low level at "
              "any measured horizon, or the high-level diagnostics are missing).")


def _action_discrimination(doc: Doc, low: dict) -> None:
    discrimination = lookup(low, "action_discrimination.random_better_fraction")
    if not isinstance(discrimination, dict) or not discrimination:
        return
    doc.h(3, "Does the model see its actions?")
    doc.p("From a recorded state, the recorded H actions (which reached the frame H steps later) compete "
          "with random action sequences; the table gives the fraction of random sequences the model's cost "
          "ranks closer to that frame. 0 = the model knows which actions reach a goal; 0.5 = blind, and a "
          "planner using it can do no better than random actions.")
    doc.table(["horizon H [steps]", "random sequences ranked better"],
              [[str(h), _fmt_scalar(v)] for h, v in discrimination.items()])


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


def _is_float(x: Any) -> bool:
    """A number, finite or not (json reads NaN as a float)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
