"""Every stage module follows the contract of stages/api.py; science imports no orchestration."""
from __future__ import annotations

import ast
import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

def _stage_modules() -> list[str]:
    """The modules pipeline.yaml names as stage entries (stages/<family>/*.py; the helpers beside them,
    api, host, evaluation, are not stages)."""
    import yaml

    spec = yaml.safe_load((ROOT / "pipeline.yaml").read_text())
    return sorted({s["entry"].split(":")[0].removeprefix("stages.") for s in spec["stages"].values()})


STAGES = _stage_modules()


def test_stage_modules_are_light_and_typed():
    # a fresh interpreter: importing every stage must not pull in torch, mujoco or zenoh
    code = ("import sys, importlib\n"
            f"for s in {STAGES!r}: importlib.import_module('stages.' + s)\n"
            "heavy = sorted(m for m in ('torch', 'mujoco', 'zenoh', 'matplotlib', 'gymnasium') if m in sys.modules)\n"
            "print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"stage modules import heavy packages at top level: {out.stdout}"
    import importlib
    assert len(STAGES) >= 12 and "pusht.plan" in STAGES and "maze.sweep" in STAGES  # both families are checked
    for s in STAGES:
        mod = importlib.import_module(f"stages.{s}")
        assert dataclasses.is_dataclass(mod.Params), s
        mod.Params()  # every field has a default
        assert callable(mod.run), s


def test_science_package_imports_no_orchestration():
    for path in (ROOT / "hwm").rglob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                names = [node.module]
            for n in names:
                assert n.split(".")[0] not in ("workers", "storage", "stages", "zenoh"), f"{path}: imports {n}"


def test_a_param_one_method_does_not_read_stays_out_of_the_other_methods_keys(tmp_path):
    """Issue 15: changing a hierarchical-only param re-ran every flat, chance and ceiling point."""
    from workers.spec import PipelineError, load_pipeline

    def keys(*sets):
        return {j.id: j.key for j in load_pipeline("pipeline.yaml", "small", sets=sets).jobs() if j.stage == "sweep"}

    base, changed = keys(), keys("sweep.hl_noise_var=2.5")
    rerun = {i for i in base if base[i] != changed[i]}
    assert rerun and all("method=hierarchical" in i for i in rerun)
    assert len(rerun) == sum("method=hierarchical" in i for i in base)
    # a CEM-only param reaches only the CEM points; a flat-only one not the hierarchical ones
    cem = keys("sweep.cem_elites=5")
    assert {i for i in base if base[i] != cem[i]} == {i for i in base if "planner=cem" in i}
    flat = keys("sweep.flat_cost_last=2")
    assert all("method=flat" in i or "method=oracle" in i for i in base if base[i] != flat[i])
    # two matrix points that differ only in an unread param would share a key: refused
    text = Path("pipeline.yaml").read_text().replace(
        "        - method: [flat]\n          planner: [cem]\n          band: [[1, 4], [5, 8]]\n",
        "        - method: [flat]\n          planner: [cem]\n          hl_every: [3, 4]\n          band: [[1, 4], [5, 8]]\n")
    assert "hl_every: [3, 4]" in text
    (tmp_path / "pipeline.yaml").write_text(text)
    with pytest.raises(PipelineError, match="differ only in params"):
        load_pipeline(tmp_path / "pipeline.yaml", "small").jobs()
