"""Scheduler, protocol, coordinator and zenoh workers: exactly-once results under faults.

The scheduler tests run in-process (no zenoh). The end-to-end tests start a real coordinator
(zenoh router in this process, or in a child for the restart test) and real worker processes
running the toy stage in ``tests/toy_stages.py``; leases are short so faults show in seconds.
Faults with real workers: tests/test_worker_faults.py; workers under attack:
tests/test_worker_security.py; on other hosts: tests/test_remote_workers.py (all three use the
helpers and the `cluster` fixture defined here).
"""
from __future__ import annotations

import collections
import hashlib
import json
import os
import signal
import socket
import time
from pathlib import Path

import pytest

from storage.store import Store
from workers import protocol as P
from workers.coordinator import Coordinator
from workers.execute import spawn_worker, stop_workers
from workers.codedigest import code_digest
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
