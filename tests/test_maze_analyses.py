"""The maze's §5 analyses (issue 30): stages that run only when named, pair each planning job with
the one model it names, and a report that reads the default rows at the analyses' own budget."""
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest

from hwm.maze.analyses import AnalysisBudgets, build_analyses
from hwm.maze.results import SweepResults, TrialRecord

REPO = Path(__file__).resolve().parent.parent
BAND = (13, 16)


@pytest.fixture(scope="module")
def small():
    from workers.spec import load_pipeline

    return load_pipeline(REPO / "pipeline.yaml", "small", [], None, 0)


def test_the_analyses_run_only_when_named_and_reuse_the_main_runs_models(small):
    p = small
    default = {j.id: j for j in p.default_selection().jobs()}
    analyses = {j.id: j for j in p.select(p.family_stages(["analyses"])).jobs()}
    assert not [i for i in default if i.startswith(("analysis_", "maze_analyses"))]  # `make all` does not run them
    assert {i for i in analyses if i.startswith("analysis_train_hwm")} and "maze_analyses" in analyses
    shared = set(default) & set(analyses)
    assert "train_hwm" in shared and all(default[i].key == analyses[i].key for i in shared)  # the same models, cached


def test_each_analysis_planning_job_takes_the_one_model_its_axes_name(small):
    jobs = {j.key: j for j in small.select(["analysis_sweep_hl", "analysis_sweep_size"]).jobs()}
    planning = [j for j in jobs.values() if j.stage.startswith("analysis_sweep")]
    assert len(planning) == 24  # 4 high levels and 2 low levels, each on 2 bands, validation and test trials
    for j in planning:
        stage, axes = (("analysis_train_hwm", ("stride", "macro_dim", "action_mode")) if j.stage == "analysis_sweep_hl"
                       else ("analysis_train_pldm", ("pred_hidden",)))
        (model_key,) = j.inputs[stage]
        assert all(jobs[model_key].matrix[a] == j.matrix[a] for a in axes), j.id


def test_a_sweep_refuses_models_that_are_not_the_ones_it_names():
    from stages.maze.sweep import Params, check_models

    low = SimpleNamespace(cfg=SimpleNamespace(hidden=128))
    high = SimpleNamespace(cfg=SimpleNamespace(macro_dim=8, action_mode="macro"))
    check_models(Params(method="hierarchical"), low, high)  # the defaults name these models
    with pytest.raises(ValueError, match="macro_dim = 4, but the high level of 'train_hwm' has macro_dim = 8"):
        check_models(Params(method="hierarchical", macro_dim=4), low, high)
    with pytest.raises(ValueError, match="action_mode = 'concat'"):
        check_models(Params(method="hierarchical", action_mode="concat"), low, high)
    with pytest.raises(ValueError, match="pred_hidden = 512"):
        check_models(Params(method="flat", pred_hidden=512), low, None)


def _results(method: str, budget: dict, solved: set[int], n: int = 10, split: str = "test", **params) -> SweepResults:
    trials = [TrialRecord(trial=i, layout="L", band=BAND, distance=14, start=(0.5, 0.5), goal=(9.5, 9.5),
                          success=i in solved, steps_to_success=100 if i in solved else None,
                          success_any_step=i in solved, steps=100, final_distance=0.1, planning_time_s=1.0,
                          replan_times_s=[0.1], seed=i, xy=[(0.5, 0.5)], subgoals_xy=None) for i in range(n)]
    return SweepResults(method=method, planner="mppi", band=BAND, budget=budget, params={"method": method, **params},
                        host={"cpu": "Fake"}, trials_key="ab" * 32, split=split, job_key="cd" * 32, max_steps=500,
                        eval_wall_s=1.0, batch_replan_s=[0.1], batch_sizes=[n], trials=trials)


def test_the_report_pairs_each_variant_with_the_default_row_at_the_analyses_budget(tmp_path):
    hier, other, flat = ({"samples": 64, "hl_samples": 512, "hl_horizon_max": 30},
                         {"samples": 64, "hl_samples": 256, "hl_horizon_max": 30}, {"samples": 128, "horizon": 48})
    results = [
        _results("hierarchical", hier, set(range(6))),  # the default high level at the analyses' budget: 60%
        _results("hierarchical", other, set(range(10))),  # ... at another budget: not the analyses' default row
        _results("hierarchical", {**hier, "hl_horizon_max": 50}, {0, 1, 2, 7}, highlevel="analysis_train_hwm", stride=6),
        _results("hierarchical", hier, {0}, highlevel="analysis_train_hwm", action_mode="concat"),
        _results("flat", flat, {0, 1, 2, 3}),
        _results("flat", flat, {0, 1, 2, 3, 4}, lowlevel="analysis_train_pldm", pred_hidden=512),
        _results("random", {"samples": 64, "horizon": 32}, set()), _results("oracle", {"samples": 64, "horizon": 32}, {0})]
    vs = {"horizon": [10, 20], "highlevel_err": [0.2, 0.3], "lowlevel_err": [0.1, 0.5], "copy_err": [1, 1],
          "crossover_horizon": 20}
    hl = [{"params": {}, "default": True, "diagnostics": {"params": 262116, "highlevel_vs_lowlevel": vs}}]
    ll = [{"params": {}, "default": True, "diagnostics": {"params": {"encoder": 3686, "predictor": 30724}}},
          {"params": {"pred_hidden": 512}, "default": False, "diagnostics": {"params": {"encoder": 3686, "predictor": 319492}}}]
    build_analyses(tmp_path, results, hl, ll, AnalysisBudgets(bands=(BAND,)), "test", {"commit": "abc"})
    md = (tmp_path / "report.md").read_text()
    # the stride-6 row: 40%, paired with the default's 60% (trial 7 only it solves, trials 3-5 only the default)
    assert "| 6 | 40% [12, 74] (n=10); +1 / −3 vs default, p = 0.62 | 50% |" in md
    assert "| 10 | 60% [26, 88] (n=10) | 77% |" in md  # the 512-sample budget's row, not the 256's 100%
    assert "| the chunk's primitive actions, concatenated | 10% [0, 45] (n=10); +0 / −5 vs default" in md
    assert "| flat, predictor width 512 (323k params) | 50% [19, 81] (n=10); +1 / −0 vs default" in md
    assert "| hierarchical (297k params: low + high level) | 60%" in md
    assert "hierarchy vs flat width 128: D ∈ [13, 16]: +2 / −0" in md  # trials 4, 5: the hierarchy's only
    assert "| chance (goal-blind cost) | 0% [0, 31] (n=10) |" in md and "| stride 10, macro 8-D | 20 |" in md
    assert (tmp_path / "horizon.png").stat().st_size > 1000


def test_the_analyses_choose_the_high_level_on_validation_trials_and_score_it_on_test_trials(tmp_path):
    hier, flat = {"samples": 64, "hl_samples": 512, "hl_horizon_max": 30}, {"samples": 128, "horizon": 48}
    s6 = {"highlevel": "analysis_train_hwm", "stride": 6}
    s14 = {"highlevel": "analysis_train_hwm", "stride": 14}
    results = [
        _results("hierarchical", hier, set(range(5))), _results("hierarchical", hier, set(range(4)), split="validation"),
        # stride 6 is the best on test (9 / 10) but not on validation: it must not be chosen
        _results("hierarchical", hier, set(range(9)), **s6), _results("hierarchical", hier, {0}, split="validation", **s6),
        _results("hierarchical", hier, set(range(7)), **s14), _results("hierarchical", hier, set(range(8)), split="validation", **s14),
        _results("flat", flat, {0}), _results("flat", flat, {0}, split="validation")]
    summary = build_analyses(tmp_path, results, [], [], AnalysisBudgets(bands=(BAND,)), "test", {})
    assert summary["chosen"] == {"hier": "hierarchical, stride 14, 8-D macro-actions", "flat": "flat, predictor width 128"}
    md = (tmp_path / "report.md").read_text()
    assert "| hierarchical, stride 14, 8-D macro-actions | **chosen** | 8 / 10 | 70% [35, 93] (n=10); +2 / −0 vs default" in md
    assert "| hierarchical, stride 6, 8-D macro-actions |  | 1 / 10 | 90%" in md


def test_a_model_without_validation_trials_stops_the_choice_with_the_fix(tmp_path):
    hier = {"samples": 64, "hl_samples": 512, "hl_horizon_max": 30}
    results = [_results("hierarchical", hier, {0}), _results("hierarchical", hier, {0}, split="validation"),
               _results("hierarchical", hier, {0, 1}, highlevel="analysis_train_hwm", stride=6)]
    summary = build_analyses(tmp_path, results, [], [], AnalysisBudgets(bands=(BAND,)), "test", {})
    assert "hier" not in summary["chosen"]
    assert "plan every configuration of the row on the validation trials too" in (tmp_path / "report.md").read_text()
