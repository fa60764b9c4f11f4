"""Zenoh workers under faults, with real worker processes: a matrix run once by two workers, SIGKILL and SIGSTOP mid-job, a restarted scheduler or coordinator, a quarantined input, two slots, a killed run's jobs with old code."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from storage.store import Store
from workers import protocol as P
from workers.coordinator import Coordinator
from workers.execute import execute, spawn_worker, stop_workers
from workers.codedigest import project_digest
from workers.scheduler import Scheduler

from tests.test_workers import (REPO, _one_artifact, cluster, done_once, executions, free_port,  # noqa: F401 - cluster: the fixture
                                make_job, matrix, wait_for)


# -- end to end over zenoh ---------------------------------------------------------------------
@pytest.mark.timeout(90)
def test_two_workers_run_a_matrix_once(tmp_path):
    log = tmp_path / "exec.log"
    jobs = matrix(20, "sweep", sleep_s=0.0, log=str(log))
    agg = make_job("agg", {"log": str(log)}, upstream=jobs)
    store = Store(tmp_path / "store")
    t0 = time.time()
    outcomes = execute(jobs + [agg], store, workers=2, port=free_port(), lease_s=5.0, log=lambda m: None)
    assert [o.status for o in outcomes] == ["done"] * 21, [(o.job.id, o.error) for o in outcomes]
    assert executions(log) == {j["key"]: 1 for j in jobs + [agg]}
    assert json.loads((store.artifact_dir(agg["key"]) / "out.json").read_text())["total"] == sum(range(20))
    sched = Scheduler.for_store(store)
    done_once(sched, [j["key"] for j in jobs + [agg]])
    workers_used = {a["worker"] for a in sched.attempts()}
    assert len(workers_used) == 2, workers_used  # both workers pulled jobs
    sched.close()
    # a second run finds everything in the store and starts nothing
    assert execute(jobs + [agg], store, workers=2, port=free_port()) == []
    print(f"21 jobs on 2 workers: {time.time() - t0:.1f} s")


@pytest.mark.timeout(60)
def test_kill9_worker_mid_job_requeues_elsewhere(cluster, tmp_path):
    start, worker = cluster
    log = tmp_path / "exec.log"
    jobs = matrix(4, "slow", sleep_s=1.5, log=str(log))
    store, sched, coord, port = start(jobs, lease_s=5.0)
    w1 = worker(port)
    victim = wait_for(lambda: next((j for j in sched.jobs() if j["state"] == "running"), None), 30, "a running job")
    wait_for(lambda: executions(log)[victim["key"]] == 1, 10, "the job to start executing")
    w2 = worker(port)
    wait_for(lambda: any(w["alive"] for w in sched.status()["workers"] if w["worker"] != victim["worker"]), 20,
             "the second worker to register")
    t_kill = time.time()
    os.kill(w1.pid, signal.SIGKILL)
    wait_for(lambda: sched.job(victim["key"])["attempt"] == 2 or sched.job(victim["key"])["state"] == "pending",
             10, "the job to be re-queued", every=0.005)
    requeue_s = coord.lost_at[victim["worker"]] - t_kill
    wait_for(lambda: sched.finished(), 40, "the run to finish")
    done_once(sched, [j["key"] for j in jobs])
    att = sched.attempts(victim["key"])
    assert att[0]["outcome"] == "lost" and att[-1]["outcome"] == "done"
    assert att[-1]["worker"] != victim["worker"]
    assert executions(log)[victim["key"]] == 2  # really ran twice, recorded once
    # re-queued by the liveliness DELETE (outcome "lost", above), not by the 5 s lease running
    # out ("expired"); how fast is bench_dispatch.py's kill9 figure, not a wall-clock assert here
    assert att[0]["error"].startswith("worker lost"), att[0]
    print(f"kill -9 -> re-queue: {requeue_s * 1000:.0f} ms")


@pytest.mark.timeout(60)
def test_sigstop_worker_lease_expires_and_stale_result_ignored(cluster, tmp_path):
    start, worker = cluster
    log = tmp_path / "exec.log"
    jobs = matrix(1, "hang", sleep_s=2.0, log=str(log))
    msgs: list[str] = []
    store, sched, coord, port = start(jobs, lease_s=1.0, log=msgs.append)
    w1 = worker(port)
    wait_for(lambda: executions(log)[jobs[0]["key"]] == 1, 30, "the job to start")
    first = sched.job(jobs[0]["key"])
    os.kill(w1.pid, signal.SIGSTOP)
    try:
        worker(port)
        wait_for(lambda: sched.job(jobs[0]["key"])["state"] == "done", 30, "the job to finish elsewhere")
        # let the stopped worker's child finish, then wake the worker: its result is stale
        wait_for(lambda: executions(log)[jobs[0]["key"]] == 2, 10, "the second execution")
        time.sleep(0.5)
    finally:
        os.kill(w1.pid, signal.SIGCONT)
    wait_for(lambda: any("ignored stale result" in m for m in msgs), 20, "the stale result to be ignored")
    att = sched.attempts(jobs[0]["key"])
    assert att[0]["worker"] == first["worker"] and att[0]["outcome"] == "expired"
    assert att[1]["outcome"] == "done" and att[1]["worker"] != first["worker"]
    done_once(sched, [jobs[0]["key"]])


def test_restarted_scheduler_requeues_jobs_of_dead_local_workers_at_once(tmp_path):
    """Issue 14: after a coordinator restart, a job whose worker process is known gone (this host,
    pid no longer exists) is re-queued at once; a live or remote worker keeps its job for a lease."""
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # its pid is now free
    here = socket.gethostname()
    db = tmp_path / "db.sqlite"
    s = Scheduler(db, lease_s=3600)
    jobs = matrix(3, "r")
    s.add_jobs(jobs)
    for w, info in (("gone", {"host": here, "pid": dead.pid}), ("alive", {"host": here, "pid": os.getpid()}),
                    ("remote", {"host": here + "-elsewhere", "pid": dead.pid})):
        s.register_worker(w, info)
        assert s.claim(w, {"cpu": 1}) is not None
    by_worker = {j["worker"]: j["key"] for j in s.jobs() if j["state"] == "running"}
    s.close()
    s2 = Scheduler(db, lease_s=3600)
    assert s2.job(by_worker["gone"])["state"] == "pending"  # not after an hour's lease
    assert s2.job(by_worker["alive"])["state"] == "running"
    assert s2.job(by_worker["remote"])["state"] == "running"
    assert s2.claim("new", {"cpu": 1})["key"] == by_worker["gone"]
    assert s2.heartbeat("gone", by_worker["gone"], 1) is False  # should it come back: told to stop


def test_coordinator_killed_and_restarted_resumes(tmp_path):
    log = tmp_path / "exec.log"
    jobs = matrix(10, "r", sleep_s=0.4, log=str(log))
    (tmp_path / "jobs.json").write_text(json.dumps(jobs))
    store = Store(tmp_path / "store")
    port = free_port()
    cmd = [sys.executable, "-m", "workers.coordinator", "--store", str(store.root), "--jobs",
           str(tmp_path / "jobs.json"), "--port", str(port), "--lease-s", "4"]
    clog = open(tmp_path / "coord.log", "wb")
    procs = []
    env = {**os.environ, "HWM_CODE_DIGEST": project_digest()}  # the tree may be edited meanwhile
    token = P.load_or_create_token(store.state_dir())  # the coordinator process reuses the store's token
    try:
        coord = subprocess.Popen(cmd, cwd=REPO, stdout=clog, stderr=clog, env=env)
        procs = [spawn_worker(port, log_file=open(tmp_path / f"w{i}.log", "wb"), code_digest=env["HWM_CODE_DIGEST"],
                              token=token) for i in range(2)]
        db = store.root / "state" / "scheduler.sqlite"
        wait_for(lambda: db.exists() and _has_jobs(db), 20, "the scheduler DB")

        def n_done():
            ro = Scheduler(db, readonly=True)
            try:
                if not ro.jobs():
                    return 0, set()
                return sum(j["state"] == "done" for j in ro.jobs()), {j["key"] for j in ro.jobs() if j["state"] == "done"}
            finally:
                ro.close()

        wait_for(lambda: n_done()[0] >= 3, 40, "3 jobs done")
        coord.kill()
        coord.wait()
        done_before = n_done()[1]
        time.sleep(1.0)  # workers keep their jobs and retry
        coord = subprocess.Popen(cmd, cwd=REPO, stdout=clog, stderr=clog, env=env)
        wait_for(lambda: n_done()[0] == 10, 60, "all 10 jobs done after the restart", every=0.2)
    finally:
        coord.terminate()
        coord.wait(timeout=10)
        stop_workers(procs)
    ex = executions(log)
    assert all(ex[k] == 1 for k in done_before), "a job finished before the crash ran again"
    assert set(ex) == {j["key"] for j in jobs}
    sched = Scheduler(store.root / "state" / "scheduler.sqlite", readonly=True)
    done_once(sched, [j["key"] for j in jobs])
    sched.close()


def _has_jobs(db: Path) -> bool:
    import sqlite3

    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as c:
            return c.execute("SELECT COUNT(*) FROM jobs").fetchone()[0] > 0
    except sqlite3.OperationalError:
        return False


@pytest.mark.timeout(60)
def test_failed_job_with_quarantined_input_recomputes_the_input(tmp_path):
    store = Store(tmp_path / "s")
    a = make_job("a", {"x": 1, "payload_kb": 1})
    b = make_job("b", {}, upstream=[a])
    sched = Scheduler(tmp_path / "db.sqlite")
    sched.add_jobs([a, b])
    coord = Coordinator(store, sched, code_digest="d", log=lambda m: None)
    t = P.LocalTransport(coord.handlers(), coord.token)
    assert t.request("register", {"worker": "w", "code_digest": "d"})[0]["ok"]
    ja = t.request("claim", {"worker": "w", "resources": {"cpu": 1}})[0]["job"]
    h, _ = t.request("complete", {"worker": "w", "key": a["key"], "attempt": ja["attempt"]})
    assert not h["ok"] and h["missing"]  # nothing recorded before the artifact is in the store
    _one_artifact(store, a)
    assert t.request("complete", {"worker": "w", "key": a["key"], "attempt": ja["attempt"]})[0]["recorded"]
    jb = t.request("claim", {"worker": "w", "resources": {"cpu": 1}})[0]["job"]
    assert jb["key"] == b["key"]
    store.quarantine(a["key"])  # what the runner does to an input that fails verification
    t.request("fail", {"worker": "w", "key": b["key"], "attempt": jb["attempt"], "error": "corrupt input"})
    again = t.request("claim", {"worker": "w", "resources": {"cpu": 1}})[0]["job"]
    assert again["key"] == a["key"] and sched.job(b["key"])["state"] == "pending"


@pytest.mark.timeout(60)
def test_one_worker_with_two_slots_runs_two_jobs_at_once(cluster, tmp_path):
    start, worker = cluster
    jobs = matrix(4, "slots", sleep_s=0.8)
    store, sched, coord, port = start(jobs, lease_s=5.0)
    worker(port, slots=2)
    wait_for(sched.finished, 40, "the run to finish", every=0.1)
    done_once(sched, [j["key"] for j in jobs])
    att = sorted(sched.attempts(), key=lambda a: a["started_at"])
    assert len({a["worker"] for a in att}) == 1
    overlaps = sum(att[i + 1]["started_at"] < att[i]["ended_at"] for i in range(len(att) - 1))
    assert overlaps >= 2, att  # with one slot no two attempts would overlap
    assert sched.status()["workers"][0]["slots"] == 2


def test_jobs_of_a_killed_run_with_old_code_are_dropped_not_run(tmp_path):
    """Issue 14, case 5: a run killed with jobs pending, a stage edited (new keys for the same job
    ids), a new run: the old rows must never be claimed (they would run the edited code under
    the old keys)."""
    s = Scheduler(tmp_path / "db.sqlite", lease_s=10)
    old = matrix(3, "sweep")
    other = make_job("other-pipeline", {"x": 9})
    s.add_jobs(old + [other])
    s.register_worker("w", {"slots": 1})
    assert s.claim("w")["key"] == old[0]["key"]  # running when the run was killed
    new = [make_job(j["id"], {**j["params"], "edited": 1}) for j in old]  # same ids, new keys
    assert sorted(s.drop_superseded(new)) == sorted(j["id"] for j in old)
    s.add_jobs(new)
    claimed = {s.claim("w")["key"] for _ in range(4)} - {None}
    assert claimed == {j["key"] for j in new} | {other["key"]}  # the other pipeline's job is kept
    assert all(s.job(j["key"]) is None for j in old)

