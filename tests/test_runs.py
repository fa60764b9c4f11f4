"""What one `hwm run` runs, and how it says so (issue 29): only its own planned jobs, jobs that
ask for more slots than its workers have, ports, interruption, bad store paths."""
from __future__ import annotations

import pytest

from storage.store import Store
from workers.cli import main as hwm
from workers.scheduler import Scheduler

from tests.test_engine import ran, toy  # noqa: F401 - the toy pipeline fixture
from tests.test_workers import executions, make_job, matrix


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
