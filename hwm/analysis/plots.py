"""The report's figures: Pareto plots, plan pictures, training curves, model diagnostics.

Every function takes plain numbers (no artifact paths, no store) and writes one PNG. matplotlib
runs on the Agg backend so reports build on headless workers.
"""
from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402
from matplotlib.ticker import FuncFormatter  # noqa: E402

from hwm.analysis.stats import pareto_frontier  # noqa: E402

# The paper's maze-plans figure: hierarchical in pink, single-level in teal. The reference rows get
# colours far from those and from each other (the simulator was a default purple next to CEM's).
METHOD_COLORS = {"flat": "#1b9e9e", "hierarchical": "#d6337f", "flat/cem": "#7a5195", "hierarchical/cem": "#8c2d04",
                 "random": "#a0a0a0", "bfs": "#2f5fd0", "oracle": "#e08a00"}
LEVEL_COLORS = {"low": "#1b9e9e", "high": "#d6337f"}
DPI = 110

plt.rcParams.update({"font.size": 10, "axes.titlesize": 11, "axes.labelsize": 10, "legend.fontsize": 8.5})


def _leading_digit(v: float) -> int:
    return int(f"{v:e}"[0]) if v > 0 else 0


def _color(name: str, i: int) -> str:
    return METHOD_COLORS.get(name) or LEVEL_COLORS.get(name) or f"C{i}"


def _save(fig, path: Path, caption: str | None = None, top: float = 1.0) -> Path:
    """Save with the caption (wrapped) under the axes; the caption names the data's provenance.

    ``top`` (figure fraction) keeps the band above it free for a figure-level title and legend.
    """
    bottom = 0.0
    if caption:
        wrapped = "\n".join(textwrap.wrap(caption, width=int(fig.get_figwidth() * 14)))
        fig.text(0.01, 0.01, wrapped, ha="left", va="bottom", fontsize=8, color="#333333")
        n_lines = wrapped.count("\n") + 1
        bottom = (0.3 + 0.17 * n_lines) / fig.get_figheight()  # inches of caption → figure fraction
    fig.tight_layout(rect=(0, bottom, 1, top))
    path = Path(path)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


# -- Pareto ----------------------------------------------------------------------------------
def pareto_plot(
    series: dict[str, list[dict]],
    path: Path,
    title: str,
    caption: str,
    paper_success: dict[str, float] | None = None,
    labels: dict[str, str] | None = None,
    short_names: dict[str, str] | None = None,
) -> Path:
    """Success rate vs mean planning time per episode, one curve (the frontier) per method.

    ``series[method]`` is a list of points ``{"time": s, "rate": 0..1, "ci": (lo, hi), "label": str}``.
    All points in one plot must come from one host class (the caller groups them), since
    planning times from different CPUs are not comparable. ``paper_success[method]`` (0..1), if
    given, is drawn as a dashed line: the paper's best-budget number, measured on other hardware.
    ``labels[method]`` is its legend entry, ``short_names[method]`` its name in the paper's line
    (both default to the series key).
    """
    labels, short_names = labels or {}, short_names or {}
    fig, ax = plt.subplots(figsize=(9.8, 5.0))
    all_t = []
    for i, (method, points) in enumerate(series.items()):
        pts = [p for p in points if p.get("time") is not None and np.isfinite(p["time"]) and p["time"] > 0]
        if pts:
            all_t += _pareto_series(ax, pts, _color(method, i), labels.get(method, method))
        if paper_success and paper_success.get(method) is not None:
            ax.axhline(100 * paper_success[method], color=_color(method, i), ls="--", lw=1, alpha=0.8,
                       label=f"paper's {short_names.get(method, method)}: {100 * paper_success[method]:.0f}% "
                             "(GPU, its best budget)")
    _time_axis(ax, all_t)
    ax.set_ylim(-4, 104)
    ax.set_xlabel("mean planning time per episode [s] (log scale)")
    ax.set_ylabel("success rate [%] (95% Clopper–Pearson CI)")
    ax.set_title(title)
    ax.grid(True, which="major", alpha=0.35)
    ax.grid(True, which="minor", alpha=0.12)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), framealpha=0.9, borderaxespad=0)
    return _save(fig, path, caption)


def _pareto_series(ax, pts: list[dict], color, name: str) -> list[float]:
    """One method's points: its frontier as a step line with filled markers, the other budgets
    hollow; returns the planning times drawn."""
    t = np.array([p["time"] for p in pts])
    r = 100 * np.array([p["rate"] for p in pts])
    lo = 100 * np.array([p["ci"][0] for p in pts])
    hi = 100 * np.array([p["ci"][1] for p in pts])
    front = pareto_frontier(list(t), list(r))
    on = np.zeros(len(pts), bool)
    on[front] = True
    yerr = np.vstack([r - lo, hi - r])
    ax.errorbar(t[on], r[on], yerr=yerr[:, on], fmt="o", color=color, capsize=3, ms=7, zorder=3)
    # The frontier: the best success reachable with at most this much planning time.
    ft, fr = t[front], r[front]
    ax.step(np.append(ft, ft[-1] * 1.4), np.append(fr, fr[-1]), where="post", color=color, lw=2,
            label=f"{name}: Pareto frontier")
    if (~on).any():
        ax.errorbar(t[~on], r[~on], yerr=yerr[:, ~on], fmt="o", mfc="white", mec=color, ecolor=color,
                    alpha=0.6, capsize=3, ms=6, label=f"{name}: other budgets")
    # Budget labels on the frontier only (the report's tables list every point). Frontier
    # success rises with time, so labels below-right of each point do not run into the next one.
    # A point crowded by the previous one (close in time and success) gets its label above-right,
    # clear of the previous label below-right.
    prev = None
    for j in front:
        crowded = prev is not None and t[j] < 1.25 * t[prev] and r[j] - r[prev] < 8
        if pts[j].get("label"):
            ax.annotate(pts[j]["label"], (t[j], r[j]), textcoords="offset points", fontsize=7.5, color=color,
                        xytext=(6, 8) if crowded else (6, -13),
                        bbox=dict(boxstyle="round,pad=0.1", fc="white", ec="none", alpha=0.75))
        prev = None if crowded else j
    return list(t)


def _time_axis(ax, all_t: list[float]) -> None:
    """A log axis of plain seconds spanning at least a decade, or a note that no time was recorded."""
    if not all_t:
        ax.text(0.5, 0.5, "no planning times recorded", transform=ax.transAxes, ha="center")
        return
    ax.set_xscale("log")
    lo, hi = min(all_t) / 1.3, max(all_t) * 1.6
    if hi / lo < 10:  # show at least one decade, so a few close points do not fill the axis
        mid = np.sqrt(lo * hi)
        lo, hi = mid / np.sqrt(10), mid * np.sqrt(10)
    ax.set_xlim(lo, hi)
    # plain seconds on the log axis (0.5, 1, 2, 5 ...) rather than 3×10^0
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.xaxis.set_minor_formatter(FuncFormatter(lambda v, _: f"{v:g}" if _leading_digit(v) in (2, 3, 5) else ""))


# -- plan pictures ---------------------------------------------------------------------------
def draw_maze(ax, layout: Sequence[str] | None, n_rows: int = 10, n_cols: int = 10) -> None:
    """Walls dark, free cells light; axes in (row, col) cell units, row 0 at the top."""
    if layout:
        grid = np.array([[1 if ch == "#" else 0 for ch in row] for row in layout])
        n_rows, n_cols = grid.shape
        ax.imshow(grid, cmap=ListedColormap(["#f4f1ea", "#4a4a4a"]), vmin=0, vmax=1,
                  extent=(0, n_cols, n_rows, 0), interpolation="nearest")
    else:
        ax.set_facecolor("#f4f1ea")
        ax.text(0.3, n_rows - 0.3, "layout unknown: walls not drawn", ha="left", va="bottom", color="#888888",
                fontsize=8)
    ax.set_xlim(0, n_cols)
    ax.set_ylim(n_rows, 0)
    ax.set_xticks(range(0, n_cols + 1, 2))
    ax.set_yticks(range(0, n_rows + 1, 2))
    ax.set_xlabel("col [cells]")
    ax.set_ylabel("row [cells]")
    ax.set_aspect("equal")


def plan_figure(panels: list[dict], path: Path, caption: str, title: str | None = None) -> Path:
    """One maze per panel with executed paths, start, goal and high-level subgoals.

    ``panels[i]`` = ``{"layout": [rows] | None, "start": (r, c), "goal": (r, c), "title": str,
    "paths": [{"method", "xy": [[r, c], ...], "subgoals": [[r, c], ...] | None, "success": bool}]}``.
    Positions are (row, col) in cell units; a point (r, c) is drawn at x = c, y = r.
    """
    n = max(1, len(panels))
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.3 * cols, 4.6 * rows + 1.2), squeeze=False)
    handles = {}
    for ax in axes.flat[len(panels):]:
        ax.axis("off")
    for ax, panel in zip(axes.flat, panels):
        draw_maze(ax, panel.get("layout"))
        for i, p in enumerate(panel.get("paths", [])):
            color = _color(p["method"], i)
            xy = np.asarray(p.get("xy") or [], float).reshape(-1, 2)
            if len(xy):
                (h,) = ax.plot(xy[:, 1], xy[:, 0], color=color, lw=2, alpha=0.9)
                handles[f"{p['method']} executed path"] = h
                if not p.get("success"):  # where a failed episode ended
                    handles[f"{p['method']} end of failed episode"] = ax.plot(
                        xy[-1, 1], xy[-1, 0], marker="X", ls="", color=color, ms=8, mec="black", mew=0.6, zorder=6)[0]
            sg = np.asarray(p.get("subgoals") or [], float).reshape(-1, 2)
            if len(sg):
                h = ax.scatter(sg[:, 1], sg[:, 0], s=40, facecolor="white", edgecolor=color, lw=1.6, zorder=4)
                handles[f"{p['method']} subgoals (prober-decoded)"] = h
        if panel.get("start") is not None:
            s = panel["start"]
            handles["start (agent)"] = ax.scatter([s[1]], [s[0]], s=140, color="#2ca02c", edgecolor="black", zorder=5)
        if panel.get("goal") is not None:
            g = panel["goal"]
            handles["goal"] = ax.scatter([g[1]], [g[0]], s=260, marker="*", color="#ffd21f", edgecolor="black", zorder=5)
        outcomes = ", ".join(f"{p['method']}: {'success' if p.get('success') else 'failure'}"
                             for p in panel.get("paths", []))
        ax.set_title(panel.get("title", "") + (f"\n{outcomes}" if outcomes else ""), fontsize=9.5)
    height = fig.get_figheight()
    ncol = max(1, min(len(handles), int(fig.get_figwidth() / 2.6)))  # entries that fit the figure's width
    rows = -(-len(handles) // ncol) if handles else 0
    top = 1 - (0.45 + 0.22 * rows) / height  # room for the title line and the legend rows
    if title:
        fig.suptitle(title, y=1 - 0.08 / height, va="top", fontsize=11.5)
    if handles:
        fig.legend(list(handles.values()), list(handles.keys()), loc="upper center", ncol=ncol,
                   fontsize=8.5, frameon=False, bbox_to_anchor=(0.5, 1 - 0.36 / height))
    return _save(fig, path, caption, top=top)


# -- training curves and diagnostics ---------------------------------------------------------
def _smooth(y: np.ndarray, window: int) -> np.ndarray:
    if window <= 1 or len(y) < 2 * window:
        return y
    kernel = np.ones(window) / window
    pad = np.concatenate([np.full(window - 1, y[0]), y])
    return np.convolve(pad, kernel, mode="valid")


def training_curves(levels: dict[str, dict[str, np.ndarray]], path: Path, caption: str) -> Path:
    """One panel per level: total loss and each loss term against the optimiser step.

    ``levels[name]`` maps array names to 1-D arrays: ``step`` (optional, the x axis), ``loss``
    (drawn black) and any loss terms.
    """
    names = list(levels) or ["(no training metrics)"]
    fig, axes = plt.subplots(1, len(names), figsize=(6.2 * len(names), 4.6), squeeze=False)
    for ax, name in zip(axes[0], names):
        metrics = levels.get(name, {})
        terms = [k for k in metrics if k != "step"]
        if not terms:
            ax.text(0.5, 0.5, "no loss arrays in metrics.npz", transform=ax.transAxes, ha="center")
            ax.set_title(name)
            continue
        # log axis when the total loss is positive; a term's zero/negative values are then not drawn
        total = np.asarray(metrics.get("loss", metrics[terms[0]]), float)
        all_positive = bool((total[np.isfinite(total)] > 0).all())
        for i, k in enumerate(sorted(terms, key=lambda k: (k != "loss", k))):
            y = np.asarray(metrics[k], float).ravel()
            step = np.asarray(metrics.get("step", np.arange(len(y))), float).ravel()
            m = min(len(y), len(step))
            y, step = y[:m], step[:m]
            ok = np.isfinite(y) & ((y > 0) if all_positive else True)
            if not ok.any():
                continue
            window = m // 50 if m >= 250 else 1  # smooth only long, noisy curves
            lw, color = (2.2, "black") if k == "loss" else (1.3, f"C{i}")
            if window > 1:
                ax.plot(step[ok], y[ok], color=color, alpha=0.15, lw=0.8)
            label = k if window == 1 else f"{k} (moving mean of {window})"
            ax.plot(step[ok], _smooth(y[ok], window), color=color, lw=lw, label=label)
        if all_positive:
            ax.set_yscale("log")
        ax.set_xlabel("optimiser step")
        ax.set_ylabel("loss" + (" (log scale)" if all_positive else ""))
        ax.set_title(name)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7.5, loc="upper right", framealpha=0.85)
    return _save(fig, path, caption)


def bar_plot(values: dict[str, float], path: Path, title: str, ylabel: str, caption: str,
             reference: tuple[float, str] | None = None) -> Path:
    """One bar per entry with its value printed on top (e.g. prober test error per level)."""
    fig, ax = plt.subplots(figsize=(6.0, 4.2))
    names = list(values)
    vals = [values[k] for k in names]
    bars = ax.bar(names, vals, color=[_color(k.split()[0], i) for i, k in enumerate(names)], width=0.55)
    for b, v in zip(bars, vals):
        ax.annotate(f"{v:.3g}", (b.get_x() + b.get_width() / 2, v), textcoords="offset points",
                    xytext=(0, 3), ha="center", fontsize=9)
    if reference:
        ax.axhline(reference[0], color="grey", ls="--", lw=1, label=reference[1])
        ax.legend(loc="upper right")
    ax.set_ylim(0, max(vals + [reference[0] if reference else 0]) * 1.25 or 1)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, axis="y", alpha=0.3)
    return _save(fig, path, caption)


def line_plot(series: dict[str, tuple[np.ndarray, np.ndarray]], path: Path, title: str, xlabel: str,
              ylabel: str, caption: str, vline: tuple[float, str] | None = None, logy: bool = False,
              dashed: Sequence[str] = (), hline: tuple[float, str] | None = None) -> Path:
    """Curves sharing an x axis (cost vs distance, prediction error vs horizon).

    Each series gets its own colour and marker; names in ``dashed`` are drawn dashed (used for
    the series that come from the high-level artifact).
    """
    fig, ax = plt.subplots(figsize=(7.5, 4.6))
    markers = "osD^vP*X"
    for i, (name, (x, y)) in enumerate(series.items()):
        x, y = np.asarray(x, float), np.asarray(y, float)
        ax.plot(x, y, marker=markers[i % len(markers)], ls="--" if name in dashed else "-",
                color=f"C{i}", lw=1.8, ms=5, label=name)
    if vline:
        ax.axvline(vline[0], color="grey", ls=":", lw=1.5, label=vline[1])
    if hline:
        ax.axhline(hline[0], color="black", ls="-.", lw=1, alpha=0.6, label=hline[1])
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    if series or vline or hline:
        ax.legend(loc="best", framealpha=0.9)
    return _save(fig, path, caption)
