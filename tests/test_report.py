"""Report stage: intervals, Pareto frontier, and a full build from a fake store."""
from __future__ import annotations

import csv
import hashlib
import json
import math
from collections import deque
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import beta

from hwm.maze import diagnostics_section, report
from hwm.maze.aggregate import evaluate_points
from hwm.maze.artifacts import load_sweep_dir
from hwm.maze.results import SweepResults, TrialRecord
from hwm.analysis.stats import clopper_pearson, pareto_frontier, success_stats

# -- intervals -------------------------------------------------------------------------------


def _beta_interval(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Clopper–Pearson from its definition: quantiles of Beta(k, n-k+1) and Beta(k+1, n-k)."""
    a = (1 - level) / 2
    lo = 0.0 if k == 0 else beta.ppf(a, k, n - k + 1)
    hi = 1.0 if k == n else beta.ppf(1 - a, k + 1, n - k)
    return lo, hi


@pytest.mark.parametrize("k,expected", [
    (0, (0.0, 0.088097)),  # upper end = 1 − 0.025^(1/40)
    (20, (0.338018, 0.661982)),
    (40, (0.911903, 1.0)),  # lower end = 0.025^(1/40)
    (33, (0.672210, 0.926617)),
])
def test_clopper_pearson_matches_beta_quantiles_and_known_values(k, expected):
    lo, hi = clopper_pearson(k, 40)
    ref = _beta_interval(k, 40)
    assert lo == pytest.approx(ref[0], abs=1e-9) and hi == pytest.approx(ref[1], abs=1e-9)
    assert lo == pytest.approx(expected[0], abs=1e-6) and hi == pytest.approx(expected[1], abs=1e-6)


def test_clopper_pearson_closed_forms_at_the_ends():
    assert clopper_pearson(0, 40)[1] == pytest.approx(1 - 0.025 ** (1 / 40), abs=1e-12)
    assert clopper_pearson(40, 40)[0] == pytest.approx(0.025 ** (1 / 40), abs=1e-12)
    assert clopper_pearson(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        clopper_pearson(5, 4)
    s = success_stats([True] * 33 + [False] * 7)
    assert (s.n, s.successes, s.success_rate) == (40, 33, 0.825)


# -- Pareto ----------------------------------------------------------------------------------


def test_pareto_frontier_hand_made_set():
    #         0    1    2    3    4    5     6
    times = [1.0, 2.0, 0.5, 4.0, 3.0, 2.0, float("nan")]
    succ = [0.40, 0.60, 0.40, 0.90, 0.55, 0.70, 1.0]
    # 2 (0.5 s, 40%) beats 0 (same success, slower); 5 beats 1 at equal time; 4 is dominated by 5;
    # 6 has no time and is left out.
    assert pareto_frontier(times, succ) == [2, 5, 3]
    assert pareto_frontier([], []) == []
    assert pareto_frontier([3.0, 1.0], [0.5, 0.5]) == [1]
    with pytest.raises(ValueError):
        pareto_frontier([1.0], [0.1, 0.2])


# -- a fake store ----------------------------------------------------------------------------
LAYOUTS = {
    "E00": ["##########", "#OOOO#OOO#", "#O##O#O#O#", "#O#OOOO#O#", "#O#O####O#",
            "#OOO#OOOO#", "###O#O##O#", "#OOO#OO#O#", "#O#OOO#OO#", "##########"],
    "E01": ["##########", "#OOOOOOOO#", "#######OO#", "#OOOOOOOO#", "#OO#######",
            "#OOOOOOOO#", "#######OO#", "#OOOOOOOO#", "#OOOOOOOO#", "##########"],
}
HOST = {"cpu": "Fake CPU 9000 @ 2.0GHz", "hostname": "fakehost", "threads": 2, "device": "cpu"}
BANDS = [(3, 6), (7, 10)]
BUDGETS = {
    "flat": [{"samples": 70, "horizon": 40}, {"samples": 250, "horizon": 40}, {"samples": 1000, "horizon": 40}],
    "hierarchical": [{"samples": 70, "hl_samples": 250, "hl_horizon": 5},
                     {"samples": 250, "hl_samples": 1000, "hl_horizon": 5}],
}


def _bfs_path(layout: list[str], start: tuple, goal: tuple) -> list[tuple]:
    prev, queue = {start: None}, deque([start])
    while queue:
        cell = queue.popleft()
        if cell == goal:
            break
        r, c = cell
        for nxt in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
            if layout[nxt[0]][nxt[1]] == "O" and nxt not in prev:
                prev[nxt] = cell
                queue.append(nxt)
    path, cell = [], goal
    while cell is not None:
        path.append(cell)
        cell = prev[cell]
    return path[::-1]


def _fake_trials(method: str, band: tuple, budget: dict, n: int, rng: np.random.Generator) -> list[dict]:
    """Trials with BFS paths in the band; success odds grow with budget, fall with band."""
    p_success = min(0.98, 0.35 + 0.12 * math.log10(budget["samples"]) + (0.25 if method == "hierarchical" else 0)
                    - 0.04 * band[0])
    trials, names = [], sorted(LAYOUTS)
    free = {k: [(r, c) for r in range(10) for c in range(10) if LAYOUTS[k][r][c] == "O"] for k in names}
    for i in range(n):
        name = names[i % len(names)]
        trial_rng = np.random.default_rng(1000 * band[0] + i)  # same start/goal for every method and budget
        for _ in range(200):
            start, goal = (tuple(free[name][j]) for j in trial_rng.choice(len(free[name]), 2, replace=False))
            path = _bfs_path(LAYOUTS[name], start, goal)
            if band[0] <= len(path) - 1 <= band[1]:
                break
        ok = bool(rng.random() < p_success)
        cells = np.array(path if ok else path[: max(2, len(path) // 2)], float) + 0.5
        xy = np.repeat(cells, 3, axis=0) + rng.normal(0, 0.08, (3 * len(cells), 2))
        subgoals = (cells[2::3] + rng.normal(0, 0.1, cells[2::3].shape)).round(3).tolist() if method == "hierarchical" else None
        t = 0.01 * budget["samples"] ** 0.8 * (0.5 if method == "hierarchical" else 1.0) * (1 + 0.2 * rng.random())
        trials.append({
            "trial": i, "layout": name, "band": list(band), "distance": len(path) - 1,
            "start": [start[0] + 0.5, start[1] + 0.5], "goal": [goal[0] + 0.5, goal[1] + 0.5], "success": ok,
            "success_any_step": ok,
            "steps_to_success": int(4 * len(xy)) if ok else None, "steps": int(4 * len(xy)),
            "final_distance": 0.3 if ok else float(np.abs(cells[-1] - (np.array(goal) + 0.5)).sum()),
            "planning_time_s": round(t * len(xy), 4), "replan_times_s": [round(t, 5)] * len(xy), "seed": i,
            "xy": xy.round(3).tolist(), "subgoals_xy": subgoals,
        })
    return trials


def write_fake_store(root: Path, n_trials: int = 12, skip: tuple | None = None) -> dict:
    """A store with sweep, train_pldm, train_hwm and layouts artifacts, written through the real
    storage API when it exists (plain directories otherwise). Returns {stage: [(key, path, params)]}."""
    try:
        from storage.store import Store
        store = Store(root / "store")
    except ImportError:
        store = None
    rng = np.random.default_rng(0)
    out: dict[str, list] = {}

    def put(stage: str, params: dict, files: dict[str, bytes]) -> None:
        key = hashlib.sha256(json.dumps([stage, params], sort_keys=True).encode()).hexdigest()
        if store is not None:
            tmp = store.new_tmp()
            path = store.artifact_dir(key)
        else:
            tmp = path = root / "plain" / key
            tmp.mkdir(parents=True)
        for name, data in files.items():
            (tmp / name).write_bytes(data)
        if store is not None:
            assert store.commit(key, tmp, {"stage": stage, "params": params})
        out.setdefault(stage, []).append((key, path, params))

    for split in ("validation", "test"):  # every budget on both: the report chooses on one, scores on the other
        for method, budgets in BUDGETS.items():
            for band in BANDS:
                for budget in budgets:
                    if skip and (method, band, budget["samples"]) == skip and split == "test":
                        continue
                    params = {"method": method, "band": list(band), "budget": budget,
                              **({"trials": "trials_val"} if split == "validation" else {})}
                    trials = [TrialRecord(**t) for t in _fake_trials(method, band, budget, n_trials, rng)]
                    results = SweepResults(
                        method=method, planner="mppi", band=band, budget={**budget, "iterations": 1}, params=params,
                        host=HOST, trials_key="ab" * 32, split=split, job_key="cd" * 32, max_steps=500,
                        eval_wall_s=1.0, batch_replan_s=[0.1], batch_sizes=[n_trials], trials=trials)
                    put("sweep", params, {"results.json": results.to_json().encode()})

    # metrics.npz and diagnostics.json as hwm.training.train_loop and the training stages write them
    steps = np.arange(600)
    for stage, scale in (("train_pldm", 1.0), ("train_hwm", 0.5)):
        obs = scale * (0.05 + np.exp(-steps / 150)) * (1 + 0.3 * rng.random(len(steps)))
        std = np.maximum(0.2 * np.exp(-steps / 80) - 0.01, 0.0)  # reaches exactly 0, as a hinge does
        arrays = {"step": steps, "loss": obs + std, "lr": np.full(len(steps), 3e-4), "step_s": np.full(len(steps), 0.2),
                  "obs": obs, "std": std}
        import io
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        if stage == "train_pldm":
            diag = {"prober": {"train_err_cells": 0.08, "test_err_cells": 0.12},
                    "cost_vs_distance": {"d": list(range(1, 9)), "cost": [0.1 * d ** 0.8 for d in range(1, 9)],
                                         "cost_same_cell": 0.02, "cost_random": 0.45, "pairs": [500] * 8},
                    "prediction": {"horizon": list(range(1, 17)), "model_err": [0.01 * h ** 1.3 for h in range(1, 17)],
                                   "copy_err": [0.08 + 0.01 * h for h in range(1, 17)], "beats_copy_until": 9,
                                   "beats_copy_at": list(range(1, 10))},
                    "one_step": {"ratio": 0.07}, "plannable": True, "config": {"channels": 16}}
        else:
            diag = {"highlevel_vs_lowlevel": {"horizon": [10, 20, 30, 40], "lowlevel_err": [0.05, 0.15, 0.3, 0.5],
                                              "highlevel_err": [0.09, 0.12, 0.16, 0.2],
                                              "copy_err": [0.2, 0.3, 0.35, 0.4], "crossover_horizon": 20},
                    "lowlevel_unchanged": True}
        put(stage, {"stage": stage}, {"metrics.npz": buf.getvalue(), "diagnostics.json": json.dumps(diag).encode()})
    put("layouts", {}, {"layouts.json": json.dumps({"format": "hwm-maze-layouts/1", "train": {},
                                                    "test": LAYOUTS}).encode()})
    return out


def _context(root: Path, store_out: dict):
    from stages.api import InputArtifact, JobContext
    inputs = {stage: [InputArtifact(stage=stage, key=k, path=Path(p), params=prm) for k, p, prm in arts]
              for stage, arts in store_out.items()}
    out = root / "job_out"
    out.mkdir()
    return JobContext(key="f" * 64, stage="report", seed=0, out=out, scratch=root / "scratch", inputs=inputs)


EXPECTED_FILES = ["report.md", "report.html", "summary.json", "trials.csv", "training_curves.png",
                  "prober_error.png", "cost_vs_distance.png", "pred_error_vs_horizon.png"] + \
    [f"pareto_band{b[0]}-{b[1]}.png" for b in BANDS] + [f"plans_band{b[0]}-{b[1]}.png" for b in BANDS]


def test_report_stage_builds_from_fake_store_and_lists_missing_point(tmp_path, monkeypatch):
    from stages.maze import report as stage
    monkeypatch.chdir(tmp_path)  # the stage writes only its artifact, never into the working directory
    store_out = write_fake_store(tmp_path, skip=("flat", (7, 10), 1000))
    ctx = _context(tmp_path, store_out)
    expected = [{"method": m, "band": list(b), "budget": bud} for m, buds in BUDGETS.items() for b in BANDS for bud in buds]
    expected.append({"method": "flat", "band": [7, 10], "budget": {"samples": 4000, "horizon": 40}})
    summary = stage.run(stage.Params(profile="quick", expected_inputs={"sweep": expected}), ctx)
    assert summary["points"] == 19 and summary["missing"] == 2  # 10 validation points, 9 test points

    for name in EXPECTED_FILES:
        assert (ctx.out / name).stat().st_size > 0, f"{name} missing or empty"
    assert not (tmp_path / "reports").exists()
    for png in ctx.out.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    s = json.loads((ctx.out / "summary.json").read_text())
    assert len(s["points"]) == 19
    want_keys = {"method", "band", "budget", "n", "successes", "success_rate", "ci95", "planning_time_s_mean",
                 "host", "trials", "split", "profile", "artifact"}
    sweep_keys = {k for k, _, _ in store_out["sweep"]}
    for pt in s["points"]:
        assert set(pt) == want_keys
        assert pt["n"] == 12 and pt["success_rate"] == pytest.approx(pt["successes"] / 12)
        assert pt["ci95"] == pytest.approx(list(clopper_pearson(pt["successes"], 12)), abs=1e-6)
        assert pt["artifact"] in sweep_keys and "Fake CPU 9000" in pt["host"] and pt["profile"] == "quick"
    missing = {(m["method"], tuple(m["band"]), m["budget"]["samples"]) for m in s["missing_points"]}
    assert missing == {("flat", (7, 10), 1000), ("flat", (7, 10), 4000)}
    assert s["provenance"]["inputs"]["sweep"] == [k for k, _, _ in store_out["sweep"]]

    md = (ctx.out / "report.md").read_text()
    missing_section = md.split("## Missing sweep points")[1]
    assert "samples=4000" in missing_section and "samples=1000" in missing_section
    assert "paper's" in md and "Fake CPU 9000" in md
    assert "`prober.test_err_cells` | 0.12" in md and "Crossover horizon: none" not in md
    assert "`config" not in md  # the model config is left out of the scalar table
    html = (ctx.out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == len(list(ctx.out.glob("*.png")))
    assert 'src="' not in html.replace('src="data:image/png;base64,', "")  # self-contained

    with open(ctx.out / "trials.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 19 * 12
    assert sum(int(r["success"]) for r in rows) == sum(pt["successes"] for pt in s["points"])


def test_report_tolerates_missing_inputs(tmp_path):
    """No training artifacts, no layouts, one sweep artifact without results.json: it still builds."""
    store_out = write_fake_store(tmp_path, n_trials=4)
    broken = tmp_path / "broken"
    broken.mkdir()
    test = [a for a in store_out["sweep"] if "trials" not in a[2]]
    sweeps = [load_sweep_dir(p, k, prm) for k, p, prm in test[:3]]  # flat, band (3, 6), test trials
    sweeps.append(load_sweep_dir(broken, "0" * 64, {"method": "flat", "band": [3, 6]}))
    # a point without trials (so without times, subgoals or paths) must not break the tables or plots
    sweeps[1].results.trials = []
    # a point timed on another CPU gets its own Pareto plot
    sweeps[2].results.host = {**HOST, "cpu": "Other CPU 1"}
    out = tmp_path / "rep"
    summary = report.build_report(out, sweeps, trainings={"low": None, "high": None}, layouts=None, profile="quick")
    assert summary["points"] == 3
    assert {"pareto_band3-6.png", "pareto_band3-6_host2.png"} <= set(summary["files"])
    assert "2 host classes" in (out / "report.md").read_text()
    md = (out / "report.md").read_text()
    assert "no results.json" in md and "diagnostics are missing" in md and "No `metrics.npz`" in md
    for name in ("report.md", "report.html", "summary.json", "trials.csv"):
        assert (out / name).stat().st_size > 0
    s = json.loads((out / "summary.json").read_text())
    assert [a["artifact"] for a in s["unusable_artifacts"]] == [sweeps[1].key, "0" * 64]
    assert any(pt["planning_time_s_mean"] is None for pt in s["points"])


def test_diagnostics_are_read_under_the_names_the_training_stages_write():
    assert diagnostics_section.lookup({"prober": {"test_err_cells": 0.12}}, "prober.test_err_cells") == 0.12
    assert diagnostics_section.lookup({"prober_test_error_cells": 0.3}, "prober.test_err_cells") is None
    assert diagnostics_section.lookup({}, "highlevel_vs_lowlevel.crossover_horizon") is None
    # the prediction block's scalar, its ragged list, an all-NaN list and unknown names are not curves;
    # a curve with some NaN (no pairs that far apart) is one, drawn with a gap
    nan = float("nan")
    d = {"prediction": {"horizon": [1, 2, 3], "model_err": [0.1, 0.2, 0.3], "copy_err": [0.3, 0.3, nan],
                        "beats_copy_until": 2, "beats_copy_at": [1, 2, 3], "other_err": [1, 2, 3]}}
    s = diagnostics_section.curves(d, "prediction")
    assert list(s) == ["model_err", "copy_err"] and s["model_err"][0].tolist() == [1, 2, 3]
    assert diagnostics_section.curves({"prediction": {"horizon": [1, 2], "copy_err": [nan, nan]}}, "prediction") == {}
    assert diagnostics_section.curves({"pred_error_vs_horizon": d["prediction"]}, "prediction") == {}
    assert diagnostics_section.curves({"cost_vs_distance": {"cost": [0.1]}}, "cost_vs_distance") == {}


# -- results.json: the sweep writes it, the report reads it ------------------------------------


def _write_sweep_results(out: Path) -> tuple:
    """results.json as stages.maze.sweep.write_results writes it, for two hand-made trials."""
    from hwm.maze.trials import Trial
    from hwm.eval import EvalResult, EvalTrial
    from stages.maze import sweep
    from stages.api import JobContext

    p = sweep.Params(method="hierarchical", band=[3, 6], budget={"samples": 70, "hl_samples": 250})
    _, budget = sweep.resolved_budget(p)
    chosen = [Trial("E00", (3, 6), (1.5, 1.5), (3.5, 3.5), 4, id=5),
              Trial("E01", (3, 6), (1.5, 1.5), (1.5, 5.5), 4, id=6)]
    eval_trials = [EvalTrial(np.zeros(2), np.zeros(2), np.ones(2), seed=s) for s in (11, 12)]
    xy = np.full((2, 9, 2), np.nan)
    xy[0, :3], xy[1, :9] = [[-3.5, 3.5], [-3.0, 3.2], [-2.5, 1.5]], -3.5
    subgoals = np.full((2, 3, 2), np.nan)
    subgoals[0, 0] = [-3.0, 2.5]
    records = [{"success": True, "steps_to_success": 2, "success_any_step": True, "steps": 2, "final_distance": 0.2,
                "planning_time_s": 0.5, "replan_times_s": [0.25, 0.25], "seed": 11},
               {"success": False, "steps_to_success": None, "success_any_step": False, "steps": 8, "final_distance": 4.0,
                "planning_time_s": 1.5, "replan_times_s": [0.5, 0.5, 0.5], "seed": 12}]
    res = EvalResult(records, xy, subgoals, np.full((2, 3, 0, 2), np.nan), [0.5, 0.5, 0.5], [2, 2, 1])
    ctx = JobContext(key="j" * 64, stage="sweep", seed=0, out=out, scratch=out / "scratch", inputs={})
    from stages.evaluation import host_record

    sweep.write_results(p, ctx, (3, 6), budget, chosen, eval_trials, res, 8, 2.0, host_record("cpu"), "t" * 64)
    return budget, records


def test_sweep_results_round_trip_from_the_writer_to_the_report(tmp_path):
    budget, records = _write_sweep_results(tmp_path)
    text = (tmp_path / "results.json").read_text()
    rec = load_sweep_dir(tmp_path, "s" * 64, {"method": "hierarchical"})
    assert rec.error is None and rec.results.to_json() == text
    res = rec.results
    assert (res.method, res.planner, res.band, res.budget, res.trials_key) == ("hierarchical", "mppi", (3, 6), budget,
                                                                                "t" * 64)
    assert res.host["device"] == "cpu" and res.host["threads"] >= 1
    assert res.params["budget"] == {"samples": 70, "hl_samples": 250}
    first, second = res.trials
    assert (first.trial, first.layout, first.band, first.start, first.goal) == (
        5, "E00", (3, 6), (1.5, 1.5), (3.5, 3.5))
    assert [(t.success, t.steps, t.planning_time_s, t.seed) for t in res.trials] == [
        (r["success"], r["steps"], r["planning_time_s"], r["seed"]) for r in records]
    assert len(first.xy) == 3 and first.xy[0] == (1.5, 1.5) and first.subgoals_xy == [(2.5, 2.0)]
    assert len(second.xy) == 9 and second.subgoals_xy is None
    (point,), problems = evaluate_points([rec], profile="quick")
    assert not problems and (point.method, point.n, point.successes, point.planning_time_s_mean) == (
        "hierarchical", 2, 1, 1.0)


@pytest.mark.parametrize("change,problem", [
    (lambda d: d.pop("planner"), "results.json: missing field 'planner'"),
    (lambda d: d.update(format="hwm-sweep-results/0"), "results.json: format 'hwm-sweep-results/0', expected"),
    (lambda d: d.pop("format"), "results.json: format None"),
    (lambda d: d["trials"][1].pop("xy"), "results.json: trials[1]: missing field 'xy'"),
    (lambda d: d["trials"][0].update(success="yes"), "results.json: trials[0].success: expected bool, got a string"),
    (lambda d: d.update(band=[3]), "results.json: band: expected [int, int], got a list"),
    (lambda d: d.update(profile="quick"), "results.json: unknown field 'profile'"),
])
def test_malformed_sweep_results_are_one_line_errors(tmp_path, change, problem):
    _write_sweep_results(tmp_path)
    doc = json.loads((tmp_path / "results.json").read_text())
    change(doc)
    (tmp_path / "results.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError) as e:
        SweepResults.from_json((tmp_path / "results.json").read_text())
    assert str(e.value).startswith(problem) and "\n" not in str(e.value)
    rec = load_sweep_dir(tmp_path, "s" * 64)
    assert rec.results is None and rec.error == str(e.value)
    with pytest.raises(ValueError, match=r"^results.json: not JSON \("):
        SweepResults.from_json("{")


def test_a_full_run_reports_no_missing_point_for_a_grid_it_never_planned():
    """`small` plans flat CEM on two of four bands; the report used to infer a full grid and list
    the other two as missing. Without a planned list (a full run) nothing is missing; with one
    (`hwm report` on a partial store) exactly the planned points without results are."""
    from hwm.maze.aggregate import Point, find_missing

    pt = lambda m, band: Point(m, band, {"samples": 128}, 20, 20, 1.0, (0.8, 1.0), 1.0, {}, "t", "test", "small", "k", [])  # noqa: E731
    points = [pt("flat", (1, 4)), pt("flat", (5, 8)), pt("flat/cem", (1, 4))]
    assert find_missing(None, points)[0] == []
    planned = [{"method": "flat", "planner": "cem", "band": [5, 8], "budget": {"samples": 128}}]
    assert find_missing(planned, points)[0] == [{"method": "flat/cem", "band": [5, 8], "budget": {"samples": 128}}]
