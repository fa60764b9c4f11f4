"""The Makefile's targets say what the README says they do (`make -n`: printed, not run)."""
from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
HWM = ".venv/bin/hwm"


def make_n(*args: str, env: dict[str, str] | None = None) -> list[str]:
    """The commands `make -n` would run (the set-up stamp taken as made)."""
    clean = {k: v for k, v in os.environ.items() if k not in ("PROFILE", "FAMILY", "WORKERS", "PORT", "TOKEN",
                                                              "CONNECT", "QUICK", "MAKEFLAGS")}
    out = subprocess.run(["make", "-n", "-o", ".venv/.installed", *args], cwd=ROOT, capture_output=True, text=True,
                         env={**clean, **(env or {})})
    assert out.returncode == 0, out.stderr
    return [ln for ln in out.stdout.splitlines() if ln.strip()]


def hwm_line(*args: str, env=None) -> str:
    (line,) = [ln for ln in make_n(*args, env=env) if ln.startswith(HWM)]
    return line[len(HWM):].split()


def test_all_runs_both_families_at_small_by_default_and_one_with_family():
    assert hwm_line("all") == ["run", "--profile", "small"]
    assert hwm_line("all", "FAMILY=maze")[-2:] == ["--family", "maze"]
    assert hwm_line("all", "FAMILY=pusht")[-2:] == ["--family", "pusht"]  # the families come from pipeline.yaml


def test_workers_and_port_reach_hwm_run():
    line = hwm_line("all", "PROFILE=quick", "WORKERS=2", "PORT=7471")
    assert line[:3] == ["run", "--profile", "quick"] and "--workers 2" in " ".join(line)
    assert "--port 7471" in " ".join(line)
    assert "--port" in " ".join(hwm_line("handwritten", "PORT=7471"))


@pytest.mark.parametrize("target", ["explain", "status", "report"])
def test_explain_status_report_follow_the_last_profile_unless_given(target):
    assert hwm_line(target) == [target]  # hwm reads the last run's profile from the store
    assert hwm_line(target, "PROFILE=quick") == [target, "--profile", "quick"]
    assert hwm_line(target, env={"PROFILE": "paper"}) == [target, "--profile", "paper"]


def test_worker_takes_connect_port_and_token():
    assert hwm_line("worker") == ["worker", "--connect", "tcp/127.0.0.1:7447"]
    assert hwm_line("worker", "PORT=7471") == ["worker", "--connect", "tcp/127.0.0.1:7471"]
    assert hwm_line("worker", "CONNECT=tcp/10.0.0.5:7447", "TOKEN=/home/me/.hwm-run-token") == [
        "worker", "--connect", "tcp/10.0.0.5:7447", "--token-file", "/home/me/.hwm-run-token"]


def test_bench_runs_every_benchmark_and_quick_passes_quick():
    (loop,) = [ln for ln in make_n("bench") if "bench/bench_*.py" in ln]
    assert "--quick" not in loop
    (loop,) = [ln for ln in make_n("bench", "QUICK=1") if "bench/bench_*.py" in ln]
    assert "--quick" in loop


def test_clean_removes_caches_and_asks_before_the_store():
    lines = " ".join(make_n("clean"))
    assert "rm -rf .pytest_cache" in lines and "__pycache__" in lines
    assert "delete the artifact store" in lines and "read ans" in lines
