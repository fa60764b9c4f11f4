"""A new experiment family with no edit of the core (issue 27): tests/toy_family's env, trials,
evaluation stage on the template and report, declared in a pipeline.yaml of its own and run by
`hwm run --family toy` through the engine."""
from __future__ import annotations

import json
import textwrap

import pytest

from storage.store import Store
from workers.cli import main as hwm
from workers.spec import load_pipeline

PIPELINE = """
version: 1
families:
  toy: {description: "a point on a plane", stages: [toy_report]}
stages:
  toy_trials: {entry: "tests.toy_family.stages.trials:run", params: {n: 8, split: test}}
  toy_trials_val: {entry: "tests.toy_family.stages.trials:run", params: {n: 6, split: validation}}
  toy_sweep:
    entry: "tests.toy_family.stages.sweep:run"
    deps: [toy_trials, toy_trials_val]
    matrix:
      - {method: [oracle], trials: [toy_trials_val, toy_trials], budget: [{samples: 4, horizon: 1}, {samples: 32, horizon: 4}]}
      - {method: [random], trials: [toy_trials], budget: [{samples: 32, horizon: 4}]}
  toy_report: {entry: "tests.toy_family.stages.report:run", deps: [toy_sweep], publish: reports/toy}
profiles:
  small: {}
"""


@pytest.mark.timeout(240)
def test_a_toy_family_runs_through_the_template_and_its_report_chooses_on_validation(tmp_path, monkeypatch, capsys):
    (tmp_path / "pipeline.yaml").write_text(textwrap.dedent(PIPELINE))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HWM_EXECUTOR", "local")
    assert hwm(["run", "--store", str(tmp_path / "store"), "--family", "toy"]) == 0
    report = [j for j in load_pipeline("pipeline.yaml").jobs() if j.stage == "toy_report"][0]
    summary = json.loads((Store(tmp_path / "store").artifact_dir(report.key) / "manifest.json").read_text())["summary"]
    # the simulator as world model reaches the goal 1.0 away in 30 steps of 0.1; chance (a goal-blind cost) does not
    assert summary["oracle"]["rate"] >= 0.75 and summary["random"]["rate"] <= 0.25
    # two oracle budgets: the table's is the one that did better on the validation trials (ties: less planning time)
    store, jobs = Store(tmp_path / "store"), load_pipeline("pipeline.yaml").jobs()
    points = [json.loads((store.artifact_dir(j.key) / "results.json").read_text()) for j in jobs if j.stage == "toy_sweep"]
    val = [q for q in points if q["method"] == "oracle" and q["split"] == "validation"]
    assert len(val) == 2 and len(points) == 5
    best = max(val, key=lambda q: (sum(q["success"]) / len(q["success"]), -q["planning_time_s"]))
    assert summary["oracle"]["budget"] == best["budget"]
    assert "| oracle |" in (tmp_path / "reports" / "toy" / "report.md").read_text()
