"""What one `hwm run` runs, and how it says so (issue 29): only its own planned jobs, jobs that
ask for more slots than its workers have, ports, interruption, bad store paths."""
from __future__ import annotations

import pytest

from storage.store import Store
from workers.cli import main as hwm
from workers.scheduler import Scheduler

from tests.test_engine import ran, toy  # noqa: F401 - the toy pipeline fixture
from tests.test_workers import executions, free_port, make_job, matrix


def test_claims_are_restricted_to_the_planned_keys(tmp_path):
    """An interrupted run's other jobs stay pending; their dependants' deps outside the plan
    (cached in the store) do not block the planned jobs."""
    s = Scheduler(tmp_path / "db.sqlite", lease_s=10)
    other = matrix(3, "pusht")
    up = make_job("up", {"x": 7})
    mine = [make_job("maze", {"x": 1}, upstream=[up])]
    s.add_jobs(other + [up] + mine)
    s.plan_only(j["key"] for j in mine)
    got = s.claim("w", {"cpu": 1})
    assert got["key"] == mine[0]["key"]  # `up` is not planned: it counts as cached
    assert s.claim("w", {"cpu": 1}) is None
    assert [s.job(j["key"])["state"] for j in other] == ["pending"] * 3


@pytest.mark.timeout(120)
def test_a_run_never_runs_the_stored_jobs_of_an_interrupted_other_run(toy, capsys):  # noqa: F811
    """`make all` stopped, then `make all FAMILY=maze`: the Push-T jobs left in the scheduler db
    must not run first (nor at all); they wait for a run that plans them."""
    store = Store(toy / "store")
    log = toy / "other.log"
    other = matrix(2, "pusht_left_over", log=str(log))
    sched = Scheduler.for_store(store)
    sched.add_jobs(other)
    sched.close()
    assert hwm(["run", "--store", str(store.root)]) == 0
    assert ran(capsys) == 6
    assert executions(log) == {}
    sched = Scheduler.for_store(store, readonly=True)
    assert [sched.job(j["key"])["state"] for j in other] == ["pending", "pending"]
    sched.close()


@pytest.mark.timeout(120)
def test_a_job_asking_for_more_slots_than_any_worker_runs_on_the_largest(toy, capsys):  # noqa: F811
    """`WORKERS=2` (1-slot workers) with stages of `resources: {cpu: 2}` used to abort after every
    other job ran ("no worker takes the waiting jobs"); now they run with 1 slot, said once."""
    text = (toy / "pipeline.yaml").read_text().replace("    outs: [b.json]\n", "    outs: [b.json]\n    resources: {cpu: 2}\n")
    (toy / "pipeline.yaml").write_text(text.replace("    outs: [a.json]\n", "    outs: [a.json]\n    resources: {cpu: 2}\n"))
    assert hwm(["run", "--store", str(toy / "store"), "--workers", "1"]) == 0
    err = capsys.readouterr().err
    assert "\n6 jobs ran, " in f"\n{err}"
    said = [ln for ln in err.splitlines() if "cpu slots and the largest worker has 1" in ln]
    assert len(said) == 1 and "5 jobs ask for 2 cpu slots" in said[0], err


@pytest.mark.timeout(120)
def test_a_local_run_without_port_picks_a_free_one_and_says_so_first(toy, capsys):  # noqa: F811
    """A second checkout's `make all` collided on 7447; --port still chooses."""
    store = str(toy / "store")
    assert hwm(["run", "--store", store, "--executor", "zenoh", "--only", "a"]) == 0
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("[")]
    assert "coordinator port " in lines[0] and "a free one" in lines[0], lines
    port = int(lines[0].split("coordinator port ")[1].split()[0])
    assert any(f"coordinator on tcp/127.0.0.1:{port}:" in ln for ln in lines)
    given = free_port()
    assert hwm(["run", "--store", store, "--executor", "zenoh", "--port", str(given)]) == 0
    err = capsys.readouterr().err
    assert f"coordinator on tcp/127.0.0.1:{given}:" in err and "a free one" not in err


def test_the_port_of_a_run_that_accepts_remote_workers_stays_the_known_one():
    from workers.coordinator import pick_port
    from workers.protocol import DEFAULT_PORT
    assert pick_port("10.0.0.5", None, allow_remote=True) == (DEFAULT_PORT, False)
    assert pick_port("127.0.0.1", 7471, allow_remote=False) == (7471, False)
    port, picked = pick_port("127.0.0.1", None, allow_remote=False)
    assert picked and port != DEFAULT_PORT


@pytest.mark.parametrize("where", ["store", "above"])
def test_a_store_path_that_is_a_file_is_one_line(toy, capsys, where):  # noqa: F811
    (toy / "afile").write_text("not a store")
    store = toy / "afile" if where == "store" else toy / "afile" / "sub"
    for cmd in (["run"], ["status"], ["explain"], ["gc", "--yes"]):
        assert hwm([*cmd, "--store", str(store)]) == 2, cmd
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "is a file, not a directory" in err[0] and "--store" in err[0], (cmd, err)


def test_a_read_only_store_is_one_line(toy, capsys, monkeypatch):  # noqa: F811
    """EROFS on state/run.lock (a store on a read-only mount) was a raw traceback. Root ignores
    file modes, so the mount's refusal is simulated where the store opens its lock."""
    import errno

    import storage.store as store_mod

    real_open = open

    def read_only(path, *a, **kw):
        if str(path).endswith(store_mod.RUN_LOCK):
            raise OSError(errno.EROFS, "Read-only file system", str(path))
        return real_open(path, *a, **kw)
    monkeypatch.setattr(store_mod, "open", read_only, raising=False)
    for cmd in (["run"], ["gc", "--yes"]):
        assert hwm([*cmd, "--store", str(toy / "store")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "is not writable (Read-only file system" in err[0] and "writable --store" in err[0], err


def _running(store: Store) -> bool:
    try:
        sched = Scheduler.for_store(store, readonly=True)
    except Exception:  # noqa: BLE001 - not created yet
        return False
    try:
        return any(j["state"] == "running" for j in sched.jobs())
    except Exception:  # noqa: BLE001 - tables not there yet
        return False
    finally:
        sched.close()


@pytest.mark.parametrize("executor", ["local", "zenoh"])
@pytest.mark.timeout(120)
def test_sigterm_says_interrupted_not_failed(toy, executor):  # noqa: F811
    import signal
    import subprocess
    import sys

    from tests.test_engine import HANG_PIPELINE, TOY_HANG
    from tests.test_workers import wait_for

    (toy / "toystages" / "h.py").write_text(TOY_HANG)
    (toy / "pipeline.yaml").write_text(HANG_PIPELINE.replace("    timeout: 3\n", ""))
    store = Store(toy / "store")
    proc = subprocess.Popen([sys.executable, "-m", "workers.cli", "run", "--store", str(store.root), "--executor",
                             executor], cwd=toy, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: _running(store), 60, "the job to run")
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, err
    assert "0 failed or skipped, 1 interrupted" in err and "  interrupted: h " in err, err
    # the summary does not call it running (a progress line before the signal may: a loaded machine
    # prints one when the job took a progress interval to start)
    summary = err[err.index(" jobs ran, "):]
    assert "running: h" not in summary and "worker" not in summary.split("\n", 1)[1], err


TOY_KILLS_ITSELF = '''
import os
import signal
from dataclasses import dataclass
from pathlib import Path
from stages.api import JobContext

@dataclass
class Params:
    marker: str = ""  # the first attempt creates it and dies by SIGKILL; the next one runs

def run(p: Params, ctx: JobContext):
    if not Path(p.marker).exists():
        Path(p.marker).write_text("killed once")
        os.kill(os.getpid(), signal.SIGKILL)
    (ctx.out / "k.txt").write_text("survived")
'''


@pytest.mark.timeout(120)
def test_a_job_killed_by_a_signal_is_retried(toy, capsys):  # noqa: F811
    """README: a job killed by a signal (or lost with its worker) is retried, up to 3 attempts."""
    (toy / "toystages" / "k.py").write_text(TOY_KILLS_ITSELF)
    (toy / "pipeline.yaml").write_text("version: 1\nstages:\n  k:\n    entry: toystages.k:run\n"
                                       f"    params: {{marker: {toy / 'marker'}}}\n    outs: [k.txt]\n"
                                       "profiles:\n  small: {}\n")
    assert hwm(["run", "--store", str(toy / "store")]) == 0
    sched = Scheduler.for_store(Store(toy / "store"), readonly=True)
    (job,) = sched.jobs()
    first, second = sched.attempts(job["key"])
    sched.close()
    assert first["outcome"] == "failed" and "killed by signal 9" in first["error"]
    assert second["outcome"] == "done" and job["state"] == "done" and job["attempt"] == 2


@pytest.mark.timeout(120)
def test_hwm_status_after_a_quick_run_shows_jobs_durations_and_the_scheduler(toy, capsys):  # noqa: F811
    store = str(toy / "store")
    assert hwm(["run", "--store", store, "--profile", "quick"]) == 0
    capsys.readouterr()
    assert hwm(["status", "--store", store]) == 0  # no --profile: the last run's (quick)
    out = capsys.readouterr().out.splitlines()
    rows = [ln.split() for ln in out if ln.startswith(("a[", "b ", "c "))]
    assert len(rows) == 6 and all(r[1] == "cached" and r[2].endswith("s") for r in rows), out
    (sched,) = [ln for ln in out if ln.startswith("scheduler:")]
    assert sched.startswith("scheduler: 6 done, 0 running, 0 ready, 0 waiting, 0 failed"), sched
    assert any(ln.strip().startswith("worker ") and "slots" in ln and "last heartbeat" in ln for ln in out), out
    assert hwm(["status", "--store", store, "--profile", "small"]) == 0  # small's b and c differ
    assert sum("not run" in ln for ln in capsys.readouterr().out.splitlines()) == 2
