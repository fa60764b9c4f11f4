"""Scheduler, protocol, coordinator and zenoh workers: exactly-once results under faults.

The scheduler tests run in-process (no zenoh). The end-to-end tests start a real coordinator
(zenoh router in this process, or in a child for the restart test) and real worker processes
running the toy stage in ``tests/toy_stages.py``; leases are short so faults show in seconds.
Workers under attack: tests/test_worker_security.py; on other hosts: tests/test_remote_workers.py
(both use the helpers and the `cluster` fixture defined here).
"""
from __future__ import annotations

import collections
import hashlib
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
from workers.codedigest import code_digest, project_digest
from workers.pipeline import job_key, job_seed
from workers.scheduler import Scheduler

REPO = Path(__file__).resolve().parent.parent


# -- fixtures ----------------------------------------------------------------------------------
TOY_DIGEST = code_digest((REPO,), "tests.toy_stages")


def make_job(name: str, params: dict, upstream: list[dict] = (), stage: str = "toy", resources=None) -> dict:
    """A job spec as the pipeline plans it (the worker recomputes its key; the id is in the seed)."""
    inputs = {"up": [j["key"] for j in upstream]} if upstream else {}
    seed = int(hashlib.sha256(name.encode()).hexdigest()[:8], 16)
    key = job_key(stage, "tests.toy_stages:run", TOY_DIGEST, params, inputs, seed)
    return {"key": key, "id": name, "stage": stage, "entry": "tests.toy_stages:run", "params": params,
            "matrix": {}, "seed": job_seed(key), "deps": [j["key"] for j in upstream], "inputs": inputs,
            "resources": resources or {"cpu": 1, "gpu": 0}, "code_digest": TOY_DIGEST, "outs": ["out.json"],
            "code_roots": [str(REPO)], "pipeline_seed": seed}


def matrix(n: int, tag: str, **params) -> list[dict]:
    return [make_job(f"{tag}[x={i}]", {"x": i, **params}) for i in range(n)]


def executions(log: Path) -> collections.Counter:
    if not log.exists():
        return collections.Counter()
    return collections.Counter(line.split()[0] for line in log.read_text().splitlines() if line.strip())


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond, timeout: float, what: str, every: float = 0.05):
    deadline = time.time() + timeout
    while time.time() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def done_once(sched: Scheduler, keys) -> None:
    """Every key done, and exactly one attempt of each recorded as the result."""
    done = collections.Counter(a["key"] for a in sched.attempts() if a["outcome"] == "done")
    for k in keys:
        assert sched.job(k)["state"] == "done", sched.job(k)
        assert done[k] == 1, (k, sched.attempts(k))


@pytest.fixture
def cluster(tmp_path):
    """A coordinator in this process + a way to start worker processes; cleans everything up."""
    made = {"coords": [], "procs": [], "scheds": []}

    def start(jobs, *, lease_s=2.0, max_attempts=3, log=None):
        store = Store(tmp_path / "store")
        sched = Scheduler.for_store(store, lease_s=lease_s, max_attempts=max_attempts)
        sched.add_jobs(jobs)
        port = free_port()
        coord = Coordinator(store, sched, f"tcp/127.0.0.1:{port}", log=log if log is not None else (lambda m: None))
        coord.start()
        made["coords"].append(coord)
        made["scheds"].append(sched)
        return store, sched, coord, port

    def worker(port, **kw):
        logf = open(tmp_path / f"worker{len(made['procs'])}.log", "wb")
        kw.setdefault("token", made["coords"][-1].token)
        p = spawn_worker(port, log_file=logf, code_digest=made["coords"][-1].code_digest, **kw)
        made["procs"].append(p)
        return p

    yield start, worker
    for p in made["procs"]:
        if p.poll() is None:
            os.kill(p.pid, signal.SIGCONT)
    stop_workers(made["procs"])
    for c in made["coords"]:
        c.close()
    for s in made["scheds"]:
        s.close()


# -- scheduler alone ---------------------------------------------------------------------------
@pytest.mark.timeout(60)
def test_scheduler_deps_resources_and_exactly_once(tmp_path):
    a, b = matrix(2, "a")
    c = make_job("c", {}, upstream=[a, b])
    g = make_job("g", {"x": 9}, resources={"cpu": 1, "gpu": 1})
    s = Scheduler(tmp_path / "db.sqlite", lease_s=10)
    assert s.add_jobs([a, b, c, g]) == 4
    assert s.add_jobs([a]) == 0  # known keys keep their state
    j1 = s.claim("w1", {"cpu": 1, "gpu": 0})
    j2 = s.claim("w2", {"cpu": 1, "gpu": 0})
    assert {j1["key"], j2["key"]} == {a["key"], b["key"]}
    assert s.claim("w3", {"cpu": 1, "gpu": 0}) is None  # c waits for a and b; g needs a GPU
    gj = s.claim("gpu-worker", {"cpu": 1, "gpu": 1})
    assert gj["key"] == g["key"]
    assert s.complete("w1", j1["key"], j1["attempt"]) is True
    assert s.complete("w1", j1["key"], j1["attempt"]) is False  # duplicate: acknowledged, ignored
    assert s.complete("w9", j2["key"], j2["attempt"]) is False  # not the holder
    assert s.claim("w3", {"cpu": 1}) is None
    assert s.complete("w2", j2["key"], j2["attempt"]) is True
    jc = s.claim("w3", {"cpu": 1})
    assert jc["key"] == c["key"] and jc["attempt"] == 1
    st = s.status()
    assert (st["done"], st["running"], st["pending"]) == (2, 2, 0)


@pytest.mark.timeout(60)
def test_scheduler_leases_failures_and_restart(tmp_path):
    t = [1000.0]
    jobs = matrix(3, "m")
    down = make_job("down", {}, upstream=jobs[2:])
    db = tmp_path / "db.sqlite"
    s = Scheduler(db, lease_s=5, max_attempts=2, clock=lambda: t[0])
    s.add_jobs(jobs + [down])
    j0 = s.claim("w1", {"cpu": 1})
    assert s.heartbeat("w1", j0["key"], 1, 0.5, "half") is True
    t[0] += 4
    assert s.expire_leases() == []  # renewed by the heartbeat
    t[0] += 2
    assert s.expire_leases() == [j0["key"]]  # 6 s > lease without a heartbeat
    assert s.heartbeat("w1", j0["key"], 1) is False  # the stale holder is told to stop
    j0b = s.claim("w2", {"cpu": 1})
    assert (j0b["key"], j0b["attempt"]) == (j0["key"], 2)
    assert s.complete("w1", j0["key"], 1) is False  # late result of attempt 1: ignored
    assert s.complete("w2", j0["key"], 2) is True
    # a lost worker's job is re-queued; the second failure exhausts max_attempts=2
    j1 = s.claim("w3", {"cpu": 1})
    assert s.worker_lost("w3") == [j1["key"]]
    j1b = s.claim("w4", {"cpu": 1})
    assert s.fail("w4", j1["key"], j1b["attempt"], "boom") is True
    assert s.job(j1["key"])["state"] == "failed" and s.job(j1["key"])["error"] == "boom"
    # restart on the same DB: done stays done, running is kept (fresh lease) for reconciliation
    j2 = s.claim("w5", {"cpu": 1})
    s.close()
    s2 = Scheduler(db, lease_s=5, max_attempts=2, clock=lambda: t[0])
    assert s2.job(j0["key"])["state"] == "done"
    assert s2.job(j2["key"])["state"] == "running"
    assert s2.heartbeat("w5", j2["key"], 1, 0.9) is True  # the worker reconciles
    assert s2.complete("w5", j2["key"], 1) is True
    nxt = s2.claim("w6", {"cpu": 1})
    assert nxt["key"] == down["key"]
    assert s2.claim("w6", {"cpu": 1}) is None
    assert s2.finished() is False
    s2.complete("w6", down["key"], 1)
    assert s2.finished() is True
    st = s2.status()
    assert st["failed"] == 1 and st["failed_jobs"][0]["error"] == "boom"


@pytest.mark.timeout(60)
def test_failed_job_fails_its_dependants(tmp_path):
    a = make_job("a", {})
    b = make_job("b", {}, upstream=[a])
    c = make_job("c", {}, upstream=[b])
    s = Scheduler(tmp_path / "db.sqlite", max_attempts=1)
    s.add_jobs([a, b, c])
    j = s.claim("w", {"cpu": 1})
    s.fail("w", j["key"], j["attempt"], "bad")
    assert [s.job(k["key"])["state"] for k in (a, b, c)] == ["failed"] * 3
    assert s.job(c["key"])["error"] == "upstream job b failed"
    assert s.finished()


# -- protocol, in-process ----------------------------------------------------------------------
def _try_status(t):
    try:
        return t.request("status", {}, timeout=1.0)[0]
    except P.NoReply:
        return None


def _one_artifact(store: Store, job: dict, payload_kb: int = 300) -> str:
    from workers.runner import execute_job

    if "payload_kb" not in job["params"]:
        job = make_job(job["id"], {**job["params"], "payload_kb": payload_kb})
    execute_job(job, store, threads=1, device="cpu")
    return job["key"]


class FlippingTransport:
    """Test double of the wire: flips one byte in the first ``n`` blob chunks it carries."""

    def __init__(self, inner, n: int = 1):
        self.inner, self.n, self.flipped = inner, n, 0

    def request(self, name, header, body=b"", timeout=5.0):
        h, b = self.inner.request(name, header, body, timeout)
        if name == "blob_get" and self.flipped < self.n and b:
            self.flipped += 1
            b = bytes([b[0] ^ 0xFF]) + b[1:]
        return h, b


def _leased(coord: Coordinator, job: dict, worker: str = "w1") -> P.LocalTransport:
    """An in-process wire on which ``worker`` is registered and holds the lease of ``job``."""
    coord.scheduler.add_jobs([job])
    t = P.LocalTransport(coord.handlers(), coord.token)
    assert t.request("register", {"worker": worker, "code_digest": coord.code_digest, "slots": 1})[0]["ok"]
    h, _ = t.request("claim", {"worker": worker, "resources": {"cpu": 1, "gpu": 0}})
    assert h["job"]["key"] == job["key"]
    return t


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


def test_a_full_disk_fails_the_job_with_one_line_naming_the_store(tmp_path, monkeypatch, capsys):
    """Issue 14's fault list: ENOSPC while a job writes its artifact is a one-line error with the fix."""
    import errno

    from workers import runner

    def full(*_a, **_k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(runner, "execute_job", full)
    job_file = tmp_path / "job.json"
    job_file.write_text(json.dumps(make_job("j", {"x": 1})))
    assert runner.main([str(job_file), "--store", str(tmp_path / "store")]) == runner.EXIT_STAGE_FAILED
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("ERROR ")]
    assert len(err) == 1 and "is full" in err[0] and str(tmp_path / "store") in err[0] and "hwm gc" in err[0]


def test_the_import_cache_is_keyed_by_content_so_an_edit_still_changes_the_closure(tmp_path, monkeypatch):
    """A cached `hwm run` reads each file's imports from a disk cache; an edited file (same path,
    same mtime even) is parsed again, and a garbled cache file is ignored, never trusted."""
    import workers.codedigest as cd

    monkeypatch.setattr(cd, "IMPORTS_CACHE", tmp_path / "cache" / "imports.json")
    monkeypatch.setattr(cd, "_parsed", None)
    pkg = tmp_path / "proj" / "stages"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "helper.py").write_text("X = 1\n")
    (pkg / "other.py").write_text("Y = 2\n")
    (pkg / "s.py").write_text("def run():\n    from stages import helper\n")
    roots = (tmp_path / "proj",)
    names = lambda: {p.name for p in cd.module_closure(roots, "stages.s")}  # noqa: E731
    assert names() == {"__init__.py", "s.py", "helper.py"} and cd.IMPORTS_CACHE.exists()
    st = (pkg / "s.py").stat()
    (pkg / "s.py").write_text("def run():\n    from stages import other\n")
    os.utime(pkg / "s.py", ns=(st.st_atime_ns, st.st_mtime_ns))  # same mtime: only the content tells
    cd._imports_of.cache_clear()
    assert names() == {"__init__.py", "s.py", "other.py"}
    cd.IMPORTS_CACHE.write_text("{not json")
    monkeypatch.setattr(cd, "_parsed", None)
    cd._imports_of.cache_clear()
    assert names() == {"__init__.py", "s.py", "other.py"}
