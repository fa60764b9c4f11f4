"""Push-T's analyses (issue 30): each planning job takes the one model its axes name, a job handed
another stage's model is refused, and the report pairs each variant with the default row at the
analyses' budget and chooses on validation trials."""
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest

from hwm.pusht.analyses import AnalysisBudgets, build_analyses
from hwm.pusht.results import PushTSweepResults, PushTTrialRecord

REPO = Path(__file__).resolve().parent.parent
HIER = {"hl_samples": 256, "hl_iterations": 10, "hl_horizon": 5, "samples": 128, "iterations": 10, "horizon": 5}
FLAT = {"samples": 128, "iterations": 10, "horizon": 5}


def test_each_pusht_analysis_job_takes_the_one_model_its_axes_name():
    from workers.spec import load_pipeline

    p = load_pipeline(REPO / "pipeline.yaml", "small", [], None, 0)
    assert not [j for j in p.default_selection().jobs() if j.stage.startswith("pusht_analys")]  # not in `make all`
    jobs = {j.key: j for j in p.select(["pusht_analysis_plan_hl", "pusht_analysis_plan_size"]).jobs()}
    planning = [j for j in jobs.values() if j.stage.startswith("pusht_analysis_plan")]
    assert len(planning) == 16  # 3 high levels and 1 low level, each at d = 50 and 75, validation and test
    for j in planning:
        stage, axes = (("pusht_analysis_train_hwm", ("macro_dim", "code_norm")) if j.stage == "pusht_analysis_plan_hl"
                       else ("pusht_analysis_train_wm", ("hidden",)))
        (model_key,) = j.inputs[stage]
        assert all(jobs[model_key].matrix[a] == j.matrix[a] for a in axes), j.id


def test_a_pusht_plan_refuses_models_that_are_not_the_ones_it_names():
    from stages.pusht.plan import Params, check_models

    low = SimpleNamespace(cfg=SimpleNamespace(hidden=256))
    high = SimpleNamespace(cfg=SimpleNamespace(macro_dim=4, code_norm="layernorm"))
    check_models(Params(method="hierarchical"), low, high)  # the defaults check nothing
    with pytest.raises(ValueError, match="macro_dim = 8, but the model of 'pusht_train_hwm' has macro_dim = 4"):
        check_models(Params(method="hierarchical", macro_dim=8), low, high)
    with pytest.raises(ValueError, match="code_norm = 'none'"):
        check_models(Params(method="hierarchical", code_norm="none"), low, high)
    with pytest.raises(ValueError, match="hidden = 512"):
        check_models(Params(method="flat", hidden=512), low, None)


def _res(method: str, budget: dict, solved: set[int], split: str = "test", d: int = 75, n: int = 10, **params):
    q = (150.0, 315.0, 256.0, 300.0, 0.0)
    trials = [PushTTrialRecord(i, d, q, q, q, i in solved, i in solved, 5 if i in solved else None, 10, 3.0, 1.0, i,
                               [(256.0, 300.0)]) for i in range(n)]
    return PushTSweepResults(method, "cem", d, budget, params, {"cpu": "Fake"}, "t" * 64, split, "k" * 64, 150, 1.0, trials)


def test_the_pusht_analyses_pair_variants_with_the_default_and_choose_on_validation(tmp_path):
    dim8 = {"highlevel": "pusht_analysis_train_hwm", "macro_dim": 8, "code_norm": "layernorm"}
    none = {"highlevel": "pusht_analysis_train_hwm", "macro_dim": 4, "code_norm": "none"}
    results = [
        _res("hierarchical", HIER, set(range(4))), _res("hierarchical", HIER, {0, 1}, "validation"),
        _res("hierarchical", {**HIER, "hl_samples": 512}, set(range(10))),  # another budget: not the default row
        _res("hierarchical", HIER, set(range(9)), **dim8), _res("hierarchical", HIER, {0}, "validation", **dim8),
        _res("hierarchical", HIER, {0, 1, 2, 3, 8}, **none), _res("hierarchical", HIER, {0, 1, 2}, "validation", **none),
        _res("flat", FLAT, {0, 1, 2}), _res("flat", FLAT, {0}, "validation"),
        _res("flat", FLAT, {0, 1}, lowlevel="pusht_analysis_train_wm", hidden=512),
        _res("flat", FLAT, {0, 1}, "validation", lowlevel="pusht_analysis_train_wm", hidden=512),
        _res("flat", FLAT, {0}, keypoint_cost="agent_only"), _res("random", FLAT, set())]
    ll = [{"params": {}, "default": True, "diagnostics": {"config": {"hidden": 256}, "params": {"encoder": 1000, "decoder": 5,
                                                                                              "predictor": 9000}}},
          {"params": {"hidden": 512}, "default": False, "diagnostics": {"config": {"hidden": 512},
                                                                        "params": {"encoder": 1000, "predictor": 33000}}}]
    hl = [{"params": {}, "default": True, "diagnostics": {"params": {"action_encoder": 500, "predictor": 20000}}}]
    summary = build_analyses(tmp_path, results, hl, ll, AnalysisBudgets(ds=(75,)), "test", {"commit": "abc"})
    md = (tmp_path / "report.md").read_text()
    assert "| hierarchical, 4-D macro-actions | 40% [12, 74] (n=10) |" in md  # the analyses' budget, not the 512's 100%
    assert "| hierarchical, 8-D macro-actions | 90% [55, 100] (n=10); +5 / −0 vs default" in md
    assert "| hierarchical, 4-D macro-actions, no LayerNorm | 50% [19, 81] (n=10); +1 / −0 vs default" in md
    assert "| flat, predictor width 512 (34k params) | 20% [3, 56] (n=10); +0 / −1 vs default" in md
    assert "| hierarchical (30k params: low + high level) | 40%" in md
    assert "| learned, the agent's goal position only | 10%" in md
    # validation picks the no-LayerNorm code (3 of 10) over 8-D (1 of 10), though 8-D is best on test
    assert summary["chosen"] == {"hier": "hierarchical, 4-D macro-actions, no LayerNorm", "flat": "flat, predictor width 512"}
