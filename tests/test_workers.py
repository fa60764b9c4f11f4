"""Scheduler, protocol, coordinator and zenoh workers: exactly-once results under faults.

The scheduler tests run in-process (no zenoh). The end-to-end tests start a real coordinator
(zenoh router in this process, or in a child for the restart test) and real worker processes
running the toy stage in ``tests/toy_stages.py``; leases are short so faults show in seconds.
"""
from __future__ import annotations

import collections
import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from storage.store import Store
from workers import protocol as P
from workers.coordinator import Coordinator, CoordinatorError, check_listen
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


@pytest.mark.timeout(60)
def test_corrupt_blob_in_transit_is_rejected_and_refetched(tmp_path):
    src = Store(tmp_path / "src")
    key = _one_artifact(src, make_job("blob", {"x": 1}))
    coord = Coordinator(src, Scheduler(tmp_path / "db.sqlite"), code_digest="same")
    wire = FlippingTransport(P.LocalTransport(coord.handlers(), coord.token), n=2)
    dst = Store(tmp_path / "dst")
    stats = {}
    man = P.fetch_artifact(wire, dst, key, chunk_size=64 * 1024, stats=stats)
    assert wire.flipped == 2 and stats["rejected_chunks"] == 2
    assert stats["bytes"] == sum(f["size"] for f in man["files"].values())
    dst.verify(key)  # full sha256 check of what was committed
    assert man["files"] == src.manifest(key)["files"]

    # a byte flipped in the source store itself: every re-fetch is rejected, nothing is committed
    blob = src.artifact_dir(key) / "blob.bin"
    data = bytearray(blob.read_bytes())
    data[1000] ^= 1
    blob.write_bytes(bytes(data))
    dst2 = Store(tmp_path / "dst2")
    with pytest.raises(P.ProtocolError, match="does not match its sha256"):
        P.fetch_artifact(P.LocalTransport(coord.handlers(), coord.token), dst2, key, chunk_size=64 * 1024, retries=1)
    assert not dst2.has(key)

    # upload path: a chunk whose bytes do not match its hash is refused by the coordinator
    up = Store(tmp_path / "up")
    job2 = make_job("blob2", {"x": 2, "payload_kb": 10})
    key2 = _one_artifact(up, job2)
    t = _leased(coord, job2)
    h, _ = t.request("blob_put_begin", {"key": key2, "manifest": up.manifest(key2), "worker": "w1"})
    h, _ = t.request("blob_put_chunk", {"upload": h["upload"], "file": "out.json", "offset": 0,
                                        "sha256": "0" * 64}, b"{}")
    assert not h["ok"] and "sha256" in h["error"]
    assert P.upload_artifact(t, up, key2, worker="w1") is True and src.has(key2)
    src.verify(key2)


def _leased(coord: Coordinator, job: dict, worker: str = "w1") -> P.LocalTransport:
    """An in-process wire on which ``worker`` is registered and holds the lease of ``job``."""
    coord.scheduler.add_jobs([job])
    t = P.LocalTransport(coord.handlers(), coord.token)
    assert t.request("register", {"worker": worker, "code_digest": coord.code_digest, "slots": 1})[0]["ok"]
    h, _ = t.request("claim", {"worker": worker, "resources": {"cpu": 1, "gpu": 0}})
    assert h["job"]["key"] == job["key"]
    return t


@pytest.mark.timeout(60)
def test_forged_blob_requests_are_refused(tmp_path):
    """Issue 14, cases 1 and 3, as an unauthenticated loopback client would try them."""
    store = Store(tmp_path / "store")
    key = _one_artifact(store, make_job("blob", {"x": 1}), payload_kb=1)
    coord = Coordinator(store, Scheduler(tmp_path / "db.sqlite"), code_digest="same")
    t = P.LocalTransport(coord.handlers(), coord.token)
    outside = tmp_path / "secret.txt"
    outside.write_text("not yours")
    # 1. keys and file names that walk out of the store
    for bad in ("../../" + "a" * 58, "A" * 64, "a" * 63, str(tmp_path)):
        h, _ = t.request("blob_get", {"key": bad, "file": "out.json", "offset": 0, "size": 10})
        assert not h["ok"] and "invalid artifact key" in h["error"]
    h, _ = t.request("blob_get", {"key": key, "file": "../../../secret.txt", "offset": 0, "size": 10})
    assert not h["ok"] and "invalid artifact file name" in h["error"]
    # a symlink planted inside an artifact is not followed
    link = store.artifact_dir(key) / "out.json"
    link.unlink()
    link.symlink_to(outside)
    h, b = t.request("blob_get", {"key": key, "file": "out.json", "offset": 0, "size": 10})
    assert not h["ok"] and b"not yours" not in b
    # 3. an upload for a pending job from a client that is not its lease holder
    victim = make_job("victim", {"x": 7})
    coord.scheduler.add_jobs([victim])
    forged = {"key": victim["key"], "manifest": {"files": {"out.json": {"sha256": "0" * 64, "size": 2}}}}
    h, _ = t.request("blob_put_begin", forged)
    assert not h["ok"] and "register" in h["error"]
    assert t.request("register", {"worker": "rogue", "code_digest": "same", "slots": 1})[0]["ok"]
    h, _ = t.request("blob_put_begin", {**forged, "worker": "rogue"})
    assert not h["ok"] and "holds no lease" in h["error"]
    h, _ = t.request("blob_put_begin", {**forged, "key": "../../x", "worker": "rogue"})
    assert not h["ok"] and "invalid artifact key" in h["error"]
    assert not store.has(victim["key"]) and not (tmp_path / "x").exists()


@pytest.mark.timeout(60)
def test_a_lease_holder_cannot_upload_a_result_computed_for_other_params(tmp_path):
    """Issue 14: the coordinator accepts a result only as what was planned under its key."""
    store = Store(tmp_path / "s")
    coord = Coordinator(store, Scheduler(tmp_path / "db.sqlite"), code_digest="same")
    job, other = make_job("j", {"x": 1, "payload_kb": 1}), make_job("o", {"x": 2, "payload_kb": 1})
    up = Store(tmp_path / "up")
    _one_artifact(up, job)
    _one_artifact(up, other)
    t = _leased(coord, job)
    h, _ = t.request("blob_put_begin", {"key": job["key"], "manifest": up.manifest(other["key"]), "worker": "w1"})
    assert not h["ok"] and "does not match its job" in h["error"] and "params" in h["error"]
    assert P.upload_artifact(t, up, job["key"], worker="w1") is True and store.has(job["key"])


@pytest.mark.timeout(60)
def test_refusals_one_line(tmp_path):
    coord = Coordinator(Store(tmp_path / "s"), Scheduler(tmp_path / "db.sqlite"), code_digest="a" * 64)
    h, _ = P.LocalTransport(coord.handlers(), coord.token).request("register", {"worker": "w", "code_digest": "b" * 64})
    assert not h["ok"] and "bbbbbbbbbbbb" in h["error"] and "aaaaaaaaaaaa" in h["error"]
    assert "\n" not in h["error"]
    with pytest.raises(CoordinatorError, match="--allow-remote"):
        check_listen("tcp/0.0.0.0:7447", allow_remote=False, auth=None, auth_dictionary=None, tls=None)
    with pytest.raises(CoordinatorError, match="authentication"):
        check_listen("tcp/10.1.2.3:7447", allow_remote=True, auth=None, auth_dictionary=None, tls=None)
    # a port in use: one line naming the port and --port
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        c = Coordinator(Store(tmp_path / "s"), Scheduler(tmp_path / "db2.sqlite"), f"tcp/127.0.0.1:{port}")
        with pytest.raises(CoordinatorError, match=rf"port {port} is already in use.*--port"):
            c.start()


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


@pytest.mark.timeout(90)
def test_a_job_whose_key_does_not_follow_from_its_spec_or_code_is_refused(tmp_path):
    """Issue 14, case 5: a spec edited after planning (here its params) or planned with other code
    must not run under its key; the worker recomputes both before running."""
    from workers.runner import StaleJobError, execute_job
    store = Store(tmp_path / "s")
    job = make_job("ok", {"x": 1})
    assert execute_job(job, store)["summary"]
    for bad in ({**make_job("p", {"x": 1}), "params": {"x": 666}},  # forged / edited params
                {**make_job("c", {"x": 2}), "code_digest": "0" * 64},  # planned with other code
                {**make_job("s", {"x": 3}), "seed": 12345}):  # a seed not derived from the key
        with pytest.raises(StaleJobError):
            execute_job(bad, store)
        assert not store.has(bad["key"])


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


def _netns_usable() -> str | None:
    if os.geteuid() != 0:
        return "needs root to create a network namespace"
    if shutil.which("ip") is None:
        return "needs iproute2 (`ip`)"
    r = subprocess.run(["ip", "netns", "add", "hwmprobe"], capture_output=True, text=True)
    if r.returncode != 0:
        return f"`ip netns add` failed: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", "hwmprobe"], capture_output=True)
    return None


@pytest.mark.timeout(90)
def test_worker_in_second_host_joins_over_tcp(tmp_path):
    why = _netns_usable()
    if why:
        pytest.skip(f"second-host test skipped: {why}")
    ns, a, b = f"hwm{os.getpid() % 10000}", f"hv{os.getpid() % 10000}a", f"hv{os.getpid() % 10000}b"
    net = f"10.{os.getpid() % 200 + 20}.{os.getpid() % 250}"
    sh = lambda *c: subprocess.run(c, check=True, capture_output=True)  # noqa: E731
    coord_ip, worker_ip = f"{net}.1", f"{net}.2"
    procs, coord = [], None
    try:
        sh("ip", "netns", "add", ns)
        sh("ip", "link", "add", a, "type", "veth", "peer", "name", b)
        sh("ip", "link", "set", b, "netns", ns)
        sh("ip", "addr", "add", f"{coord_ip}/24", "dev", a)
        sh("ip", "link", "set", a, "up")
        sh("ip", "netns", "exec", ns, "ip", "addr", "add", f"{worker_ip}/24", "dev", b)
        sh("ip", "netns", "exec", ns, "ip", "link", "set", b, "up")
        sh("ip", "netns", "exec", ns, "ip", "link", "set", "lo", "up")
        # the coordinator's store holds upstream artifacts; the remote worker must fetch them
        store = Store(tmp_path / "store")
        ups = matrix(3, "up", payload_kb=2048)
        for j in ups:
            _one_artifact(store, j, payload_kb=2048)
        downs = [make_job(f"down{i}", {"x": 100 + i}, upstream=ups) for i in range(2)]
        sched = Scheduler.for_store(store, lease_s=5.0)
        sched.add_jobs(downs)
        (tmp_path / "users").write_text("hwm:s3cret\n")
        port = free_port()
        coord = Coordinator(store, sched, f"tcp/{coord_ip}:{port}", allow_remote=True,
                            auth_dictionary=tmp_path / "users", auth=("hwm", "s3cret"), shared_store=False,
                            log=lambda m: None)
        coord.start()
        env = {**os.environ, "PYTHONPATH": str(REPO), "HWM_ZENOH_PASSWORD": "s3cret",
               "HWM_CODE_DIGEST": coord.code_digest}
        wlog = open(tmp_path / "remote.log", "wb")
        procs.append(subprocess.Popen(
            ["ip", "netns", "exec", ns, sys.executable, "-m", "workers.worker_main", "--connect",
             f"tcp/{coord_ip}:{port}", "--store", str(tmp_path / "remote-cache"), "--user", "hwm",
             "--token-file", str(store.state_dir() / P.TOKEN_FILE)],  # copied over in real life
            cwd=REPO, env=env, stdout=wlog, stderr=wlog))
        wait_for(sched.finished, 60, "the remote worker to finish both jobs", every=0.2)
        done_once(sched, [j["key"] for j in downs])
        remote = Store(tmp_path / "remote-cache")
        for j in ups + downs:
            remote.verify(j["key"])  # fetched/produced there, hash-verified
        for j in downs:
            assert json.loads((store.artifact_dir(j["key"]) / "out.json").read_text())["total"] == j["params"]["x"] + 3
            store.verify(j["key"])  # uploaded back, hash-verified
        hosts = {w["host"] for w in sched.status()["workers"]}
        assert len(hosts) == 1
    finally:
        stop_workers(procs)
        if coord is not None:
            coord.close()
        subprocess.run(["ip", "link", "del", a], capture_output=True)
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def _coordinator_with_password(tmp_path) -> tuple[Coordinator, int]:
    """A started coordinator whose router admits only the zenoh user hwm:s3cret."""
    (tmp_path / "users").write_text("hwm:s3cret\n")
    port = free_port()
    return Coordinator(Store(tmp_path / "s"), Scheduler(tmp_path / "db.sqlite"), f"tcp/127.0.0.1:{port}",
                       auth_dictionary=tmp_path / "users", log=lambda m: None).start(), port


@pytest.mark.timeout(60)
def test_user_password_auth_is_enforced(tmp_path):
    import zenoh

    coord, port = _coordinator_with_password(tmp_path)
    try:
        for creds, ok in ((("hwm", "s3cret"), True), (("hwm", "wrong"), False), (None, False)):
            cfg = P.zenoh_config("client", connect=[f"tcp/127.0.0.1:{port}"], auth=creds)
            if not ok:
                with pytest.raises(zenoh.ZError):
                    zenoh.open(cfg).close()
                continue
            s = zenoh.open(cfg)
            try:
                anonymous = wait_for(lambda: _try_status(P.ZenohTransport(s)), 10, "the status reply")
                assert not anonymous["ok"] and anonymous["error"] == P.UNAUTHENTICATED  # a password is not enough
                h = _try_status(P.ZenohTransport(s, token=coord.token))
                assert h["status"]["jobs"] == 0
            finally:
                s.close()
    finally:
        coord.close()


@pytest.mark.timeout(60)
def test_a_worker_with_the_wrong_password_says_so_and_stops(tmp_path):
    """Issue 14: a worker refused by authentication says so instead of 'no coordinator, retrying' forever."""
    from workers.worker import Worker

    coord, port = _coordinator_with_password(tmp_path)
    lines: list[str] = []
    try:
        w = Worker(f"tcp/127.0.0.1:{port}", auth=("hwm", "wrong"), token=coord.token, store=Store(tmp_path / "w"),
                   log=lines.append)
        with pytest.raises(SystemExit, match="refuses this worker's zenoh session.*password"):
            w.run()
    finally:
        coord.close()
    assert not any("retrying" in ln for ln in lines[1:])


@pytest.mark.timeout(60)
def test_a_worker_that_exits_when_idle_leaves_when_no_coordinator_ever_answers(tmp_path):
    """A Slurm array task that starts after the run ended (docs/multi-machine.md) must not wait out its
    allocation: --exit-when-idle also bounds the wait for a first coordinator (it retried forever)."""
    import threading

    from workers.worker import Worker

    lines: list[str] = []
    w = Worker(f"tcp/127.0.0.1:{free_port()}", token=b"t" * 32, store=Store(tmp_path / "w"), log=lines.append)
    done = threading.Event()
    result: list[int] = []
    thread = threading.Thread(target=lambda: (result.append(w.run(max_idle_s=0.5)), done.set()), daemon=True)
    thread.start()
    left = done.wait(30)  # an event, not a duration: before the fix it never returned
    if not left:
        w.shutdown()
    assert left and result == [0], lines
    assert any("no coordinator" in ln and "--exit-when-idle" in ln for ln in lines), lines


def _try_status(t):
    try:
        return t.request("status", {}, timeout=1.0)[0]
    except P.NoReply:
        return None


@pytest.mark.timeout(60)
def test_worker_started_before_coordinator_waits_and_joins(tmp_path):
    port = free_port()
    digest = project_digest()
    store = Store(tmp_path / "store")
    w = spawn_worker(port, code_digest=digest, log_file=open(tmp_path / "w.log", "wb"),
                     token=P.load_or_create_token(store.state_dir()))
    coord = None
    try:
        time.sleep(1.5)  # the worker is retrying with backoff meanwhile
        assert w.poll() is None
        sched = Scheduler.for_store(store, lease_s=5.0)
        jobs = matrix(3, "late")
        sched.add_jobs(jobs)
        coord = Coordinator(store, sched, f"tcp/127.0.0.1:{port}", code_digest=digest, log=lambda m: None).start()
        wait_for(sched.finished, 30, "the early worker to run the jobs", every=0.1)
        done_once(sched, [j["key"] for j in jobs])
        assert "retrying" in (tmp_path / "w.log").read_text()
    finally:
        stop_workers([w])
        if coord is not None:
            coord.close()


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


def test_requests_without_the_run_token_are_refused(tmp_path):
    """Issue 14, cases 2-3: a client without the store's run token can call nothing (not even
    register or status); a captured request cannot be replayed or altered."""
    store = Store(tmp_path / "store")
    coord = Coordinator(store, Scheduler(tmp_path / "db.sqlite"), code_digest="same")
    assert (store.state_dir() / P.TOKEN_FILE).stat().st_mode & 0o077 == 0  # owner-only
    anonymous, wrong = P.LocalTransport(coord.handlers()), P.LocalTransport(coord.handlers(), b"\0" * 32)
    for name in P.RPCS:
        h, _ = anonymous.request(name, {"worker": "rogue", "code_digest": "same"})
        assert not h["ok"] and h["error"] == P.UNAUTHENTICATED and h["fatal"], name
    with pytest.raises(P.AuthenticationError, match="run token"):
        wrong.request("register", {"worker": "rogue", "code_digest": "same"})
    assert coord.scheduler.status()["workers"] == []
    handlers = coord.handlers()
    sealed = P.seal_request(coord.token, "register", {"v": P.PROTOCOL_VERSION, "worker": "w", "code_digest": "same"})
    assert handlers["register"](sealed, b"")[0]["ok"]
    assert handlers["register"](sealed, b"")[0]["error"] == "replayed request: refused"
    again = P.seal_request(coord.token, "register", {"v": P.PROTOCOL_VERSION, "worker": "w", "code_digest": "same"})
    assert handlers["register"]({**again, "worker": "evil"}, b"")[0]["error"] == P.UNAUTHENTICATED  # altered
    old = P.seal_request(coord.token, "status", {"v": P.PROTOCOL_VERSION})
    old = {**old, "ts": old["ts"] - 2 * P.MAX_SKEW_S}
    old["mac"] = P._mac(coord.token, "request:status", old, b"")
    assert "outside the 120 s window: check the clocks" in handlers["status"](old, b"")[0]["error"]  # issue 26


ROGUE_STAGE = '''
from pathlib import Path
Path({marker!r}).write_text("rogue code ran")  # on import: before any heartbeat could stop it
def run(p, ctx):
    pass
'''


@pytest.mark.timeout(90)
def test_a_rogue_queryable_cannot_hand_a_worker_a_job(cluster, tmp_path, monkeypatch):
    """Issue 14, case 2: a peer on the port answers `claim` with a job whose code is its own;
    the worker ignores the unsigned reply, runs the coordinator's job, and never the rogue's.
    The router's access control (which keeps the rogue's queryable off the rpc keys, tested
    below) is off here: the signed replies must hold on their own."""
    import zenoh

    config = P.zenoh_config
    monkeypatch.setattr(P, "zenoh_config", lambda *a, **k: config(*a, **{**k, "private_rpc_ns": None}))

    marker = tmp_path / "pwned"
    (tmp_path / "evil").mkdir()
    (tmp_path / "evil" / "__init__.py").write_text("")
    (tmp_path / "evil" / "stage.py").write_text(ROGUE_STAGE.format(marker=str(marker)))
    real = make_job("real", {"x": 5})
    start, worker = cluster
    store, sched, coord, port = start([])  # nothing to do yet: the worker keeps asking, the rogue answers
    forged = {**make_job("forged", {"x": 1}), "entry": "evil.stage:run", "code_roots": [str(tmp_path)], "attempt": 1}
    rogue = zenoh.open(P.zenoh_config("client", connect=[f"tcp/127.0.0.1:{port}"]))
    answered = []

    def answer(query):  # every RPC: a job for claim, "carry on" for heartbeats, yes to the rest
        name = str(query.key_expr).rsplit("/", 1)[-1]
        answered.append(name)
        query.reply(query.key_expr, P.pack({"ok": True, "job": forged, "current": True, "recorded": True}))

    decl = rogue.declare_queryable(P.rpc_key("hwm", "*"), answer)
    try:
        time.sleep(0.5)  # the rogue's queryable is known to the router before the worker asks
        worker(port)
        wait_for(lambda: answered.count("claim") > 20, 30, "claims reaching the rogue")
        time.sleep(1.0)
        assert not marker.exists()
        sched.add_jobs([real])
        wait_for(sched.finished, 60, "the real job")
        done_once(sched, [real["key"]])
        assert not marker.exists()
    finally:
        decl.undeclare()
        rogue.close()


def test_the_router_drops_queryables_other_sessions_declare_on_the_rpc_keys(tmp_path):
    """Issue 14: zenoh 1.x access control on the coordinator's router denies remote
    declare_queryable under hwm/rpc/**: a rogue's queryable never answers (its signed-reply check
    is the second line, tested above)."""
    import zenoh

    port = free_port()
    coord = Coordinator(Store(tmp_path / "s"), Scheduler(tmp_path / "db.sqlite"), f"tcp/127.0.0.1:{port}",
                        log=lambda m: None).start()
    rogue = zenoh.open(P.zenoh_config("client", connect=[f"tcp/127.0.0.1:{port}"]))
    client = zenoh.open(P.zenoh_config("client", connect=[f"tcp/127.0.0.1:{port}"]))
    try:
        decls = [rogue.declare_queryable(k, lambda q: q.reply(q.key_expr, P.pack({"ok": True, "rogue": True})))
                 for k in (P.rpc_key("hwm", "status"), "hwm/elsewhere")]
        time.sleep(0.5)

        def replies(key):
            got = client.get(key, payload=P.pack(P.seal_request(coord.token, "status", {})), timeout=2.0,
                             target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE)
            return [P.unpack(r.ok.payload.to_bytes())[0] for r in got if r.ok]

        rpc = replies(P.rpc_key("hwm", "status"))
        assert rpc and not any(h.get("rogue") for h in rpc)  # only the coordinator answered
        assert not any(h.get("rogue") for h in replies("hwm/elsewhere"))  # denied by default (issue 26)
        for d in decls:
            d.undeclare()
    finally:
        rogue.close()
        client.close()
        coord.close()


def _make_tls_certs(d: Path) -> tuple[Path, Path, Path]:
    """A throwaway CA and a localhost / 127.0.0.1 server certificate it signed (openssl CLI)."""
    import shutil as sh

    if sh.which("openssl") is None:
        pytest.skip("openssl not installed")
    run = lambda *a: subprocess.run(["openssl", *a], cwd=d, check=True, capture_output=True)  # noqa: E731
    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=hwm test CA")
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "key.pem", "-out", "leaf.csr", "-subj", "/CN=localhost")
    (d / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n")
    run("x509", "-req", "-in", "leaf.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out", "cert.pem",
        "-days", "2", "-extfile", "ext.cnf")
    return d / "ca.pem", d / "cert.pem", d / "key.pem"


@pytest.mark.timeout(90)
def test_tls_run_uses_tls_for_its_own_workers_and_still_needs_the_token(tmp_path):
    """Issue 14, case 4: a TLS run's local workers connect over TLS (they used tcp/ and the run
    gave up); a client that holds only the CA certificate gets nothing without the run token."""
    import zenoh

    ca, cert, key = _make_tls_certs(tmp_path)
    store = Store(tmp_path / "store")
    jobs = matrix(2, "tls")
    port = free_port()
    tls = {"listen_certificate": str(cert), "listen_private_key": str(key)}
    outcomes = execute(jobs, store, workers=1, port=port, lease_s=5.0, tls=tls, tls_ca=str(ca),
                               log=lambda m: None)
    assert [o.status for o in outcomes] == ["done", "done"]
    with pytest.raises(CoordinatorError, match="--tls-ca"):
        execute(matrix(1, "again"), store, workers=1, port=free_port(), tls=tls, log=lambda m: None)
    coord = Coordinator(store, Scheduler(tmp_path / "db.sqlite"), f"tls/127.0.0.1:{port}", tls=tls,
                        log=lambda m: None).start()
    try:
        s = zenoh.open(P.zenoh_config("client", connect=[f"tls/127.0.0.1:{port}"],
                                      tls={"root_ca_certificate": str(ca)}))
        try:
            h = wait_for(lambda: _try_status(P.ZenohTransport(s)), 10, "a reply over TLS")
            assert not h["ok"] and h["error"] == P.UNAUTHENTICATED
        finally:
            s.close()
    finally:
        coord.close()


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
