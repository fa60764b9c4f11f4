"""Every stage module follows the contract of stages/api.py; science imports no orchestration."""
from __future__ import annotations

import ast
import dataclasses
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
STAGES = sorted(p.stem for p in (ROOT / "stages").glob("*.py") if p.stem not in ("__init__", "api", "host"))  # helpers, not stages


def test_stage_modules_are_light_and_typed():
    # a fresh interpreter: importing every stage must not pull in torch, mujoco or zenoh
    code = ("import sys, importlib\n"
            f"for s in {STAGES!r}: importlib.import_module('stages.' + s)\n"
            "heavy = sorted(m for m in ('torch', 'mujoco', 'zenoh', 'matplotlib', 'gymnasium') if m in sys.modules)\n"
            "print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"stage modules import heavy packages at top level: {out.stdout}"
    import importlib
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
