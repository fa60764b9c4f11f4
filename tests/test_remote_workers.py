"""Workers on other hosts: over TCP from a second network namespace, user/password auth, a worker that waits for its coordinator or leaves when idle."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time

import pytest

from storage.store import Store
from workers import protocol as P
from workers.coordinator import Coordinator
from workers.execute import spawn_worker, stop_workers
from workers.codedigest import project_digest
from workers.scheduler import Scheduler

from tests.test_workers import REPO, _one_artifact, _try_status, done_once, free_port, make_job, matrix, wait_for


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

