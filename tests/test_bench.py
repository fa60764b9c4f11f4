"""Every benchmark has a quick mode that finishes (`make bench` used to hang 600 s on a worker
started without the run token). Timing is the benchmarks' business; here only that each one
runs to the end and writes its JSON."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
BENCHES = sorted(p.name for p in (REPO / "bench").glob("bench_*.py"))


def test_there_are_benchmarks():
    assert {"bench_dispatch.py", "bench_planning.py", "bench_security.py", "bench_training.py"} <= set(BENCHES)


@pytest.mark.parametrize("bench", BENCHES)
@pytest.mark.timeout(400)
def test_each_benchmark_runs_its_quick_mode(bench, tmp_path):
    out = tmp_path / "out.json"
    proc = subprocess.run([sys.executable, str(REPO / "bench" / bench), "--quick", "--out", str(out)], cwd=REPO,
                          capture_output=True, text=True, timeout=380, env={**os.environ, "MUJOCO_GL": "egl"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(out.read_text())["quick"] is True
