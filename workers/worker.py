"""A pull worker: ``hwm worker --connect tcp/HOST:7447 --slots N``.

Loop: connect (zenoh client; retry with backoff while no coordinator), register (code digest
checked), then for each free slot claim a job, fetch its inputs by hash into the local store,
run it in a child process (``python -m workers.runner``: a crash loses only that job, torch
threads stay isolated), heartbeat its progress, upload the artifact, report the result. A
report that gets no answer (coordinator gone) is kept and re-sent until acknowledged; a
heartbeat answered "not current" (the job was given to someone else) kills the child.
"""
from __future__ import annotations

import contextlib
import os
import queue
import socket
import sys
import tempfile
import threading
import time
import uuid
from collections import deque
from pathlib import Path
from typing import Any, Callable

from storage.store import Store, owned_dir
from workers import protocol as P
from workers.codedigest import UnsafeCodeRoot, project_digest
from workers.jobproc import RunningJob, run_child
from workers.runner import EXIT_STAGE_FAILED, execute_job

EXIT_REFUSED = 4  # refused by the coordinator (code digest, token): restarting it would not help


def _log(msg: str) -> None:
    print(f"[worker {os.getpid()}] {msg}", file=sys.stderr, flush=True)


class Worker:
    def __init__(self, connect: str, *, slots: int = 1, gpus: int = 0, store: Store | None = None,
                 shared_store: bool | str = False, ns: str = "hwm", code_digest: str | None = None,
                 worker_id: str | None = None, auth: tuple[str, str] | None = None, tls: dict[str, str] | None = None,
                 poll_s: float = 0.05, isolation: str = "subprocess", parent_pid: int | None = None,
                 device: str = "auto", transport: P.Transport | None = None, token: bytes | None = None,
                 log: Callable[[str], None] = _log):
        self.connect, self.slots, self.gpus, self.ns, self.run_token = connect, slots, gpus, ns, token
        self.shared_store = shared_store
        # a store of its own: never one another local user made first (and filled)
        self.store = store or Store(owned_dir(Path(tempfile.gettempdir()) / f"hwm-worker-{os.getuid()}"))
        if store is not None and not shared_store:
            owned_dir(store.root, private=False)
        self._computed: set[str] = set()  # keys this process computed: the only local artifacts it uploads
        # HWM_CODE_DIGEST: set by the coordinator for local workers it spawns from its own checkout
        self.code_digest = code_digest or os.environ.get("HWM_CODE_DIGEST") or project_digest()
        self.host = socket.gethostname()
        self.worker_id = worker_id or f"{self.host}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        self.auth, self.tls, self.poll_s, self.isolation = auth, tls, poll_s, isolation
        self.parent_pid, self.device, self.log = parent_pid, device, log
        self.stop = threading.Event()
        self._wake = threading.Event()  # a job finished or we are stopping: look now, not at poll_s
        self.session = self.token = None
        self.transport = transport  # given: a coordinator in this process (hwm run --executor local), no zenoh
        self.registered = False
        self.heartbeat_s = 1.0
        self.running: dict[str, RunningJob] = {}
        self.reports: deque[tuple[str, dict[str, Any], RunningJob]] = deque()  # unacknowledged complete/fail
        self.stats = {"claimed": 0, "done": 0, "failed": 0, "stale": 0, "fetch": {}}
        self.dispatch_s: list[float] = []  # per job: result-to-result interval minus execution time
        self._last_ack: float | None = None
        self._queue: queue.Queue[RunningJob | None] = queue.Queue()
        self._slot_threads: list[threading.Thread] = []

    def shutdown(self) -> None:
        self.stop.set()
        self._wake.set()

    def _idle(self, seconds: float) -> None:
        self._wake.wait(seconds)
        self._wake.clear()

    # -- connection --------------------------------------------------------------------------
    def _open(self) -> None:
        import zenoh

        cfg = P.zenoh_config("client", connect=[self.connect], auth=self.auth, tls=self.tls)
        self.session = zenoh.open(cfg)
        self.token = self.session.liveliness().declare_token(P.worker_token_key(self.ns, self.worker_id))
        self.transport = P.ZenohTransport(self.session, self.ns, self.run_token)

    def close(self) -> None:
        for rj in list(self.running.values()):
            rj.cancel()
        for rj in list(self.running.values()):
            rj.finished.wait(timeout=5)
        for _ in self._slot_threads:
            self._queue.put(None)
        with contextlib.suppress(Exception):  # already gone
            if self.token is not None:
                self.token.undeclare()
        if self.session is not None:
            try:
                self.session.close()
            finally:
                self.session, self.token = None, None

    def _register(self) -> None:
        h, _ = self.transport.request("register", {"worker": self.worker_id, "host": self.host, "pid": os.getpid(),
                                                   "slots": self.slots, "code_digest": self.code_digest,
                                                   "resources": {"cpu": self.slots, "gpu": self.gpus}})
        if not h.get("ok"):
            if h.get("fatal"):
                raise SystemExit(h["error"])
            raise P.ProtocolError(h.get("error", "register refused"))
        self.heartbeat_s = float(h["heartbeat_s"])
        if self.shared_store:
            root = self.shared_store if isinstance(self.shared_store, str) else h.get("shared_store")
            if not root:
                raise SystemExit("--shared-store: the coordinator does not offer a shared store; give its path")
            self.store = Store(root)
        self.registered = True
        self.log(f"registered as {self.worker_id} ({self.slots} slots, store {self.store.root})")

    def _rpc(self, name: str, header: dict[str, Any], body: bytes = b"", timeout: float = 5.0):
        """One request; an 'unknown worker' answer (coordinator restarted) re-registers once."""
        h, b = self.transport.request(name, {"worker": self.worker_id, **header}, body, timeout)
        if not h.get("ok") and h.get("register"):
            self.registered = False
            self._register()
            h, b = self.transport.request(name, {"worker": self.worker_id, **header}, body, timeout)
        return h, b

    # -- main loop ---------------------------------------------------------------------------
    def _connect(self, give_up_s: float | None = None) -> bool:
        """Open the session, retrying with backoff while no coordinator is there yet; False when
        none answered within ``give_up_s`` (--exit-when-idle: a Slurm task queued past the run's
        end would otherwise wait out its whole allocation)."""
        tries = refused = 0
        start = time.time()
        while not self.stop.is_set() and self.transport is None:
            if give_up_s is not None and time.time() - start > give_up_s:
                return False
            try:
                self._open()
            except Exception as e:  # noqa: BLE001 - no router yet, or it refuses us
                self.close()
                # zenoh says the same for both; a port that accepts TCP but not our session refuses us
                refused = refused + 1 if _accepts_tcp(self.connect) else 0
                if refused >= 3:
                    raise SystemExit(f"{self.connect} accepts connections but refuses this worker's zenoh session: "
                                     "a wrong --user or password ($HWM_ZENOH_PASSWORD), or TLS settings (--tls-ca) "
                                     "that do not match the coordinator's") from None
                if tries == 0:
                    self.log(f"no coordinator at {self.connect} ({P.zenoh_error(e)}); retrying")
                wait = P.backoff(tries)
                self.stop.wait(wait if give_up_s is None else max(0.0, min(wait, start + give_up_s - time.time())))
                tries += 1
        return True

    def run(self, *, max_idle_s: float | None = None) -> int:
        """Work until stopped (SIGTERM/SIGINT in ``main``); returns an exit code."""
        if not self._connect(max_idle_s):
            self.log(f"no coordinator at {self.connect} within {max_idle_s:g} s (--exit-when-idle); exiting")
            return 0
        last_hb, idle_since, down_since, tries = 0.0, time.time(), None, 0

        def idle_too_long() -> bool:
            return (max_idle_s is not None and not self.running and not self.reports
                    and time.time() - idle_since > max_idle_s)
        try:
            while not self.stop.is_set():
                if self.parent_pid is not None and os.getppid() != self.parent_pid:
                    self.log("parent process gone; exiting")
                    break
                try:
                    if not self.registered:
                        self._register()
                    self._send_reports()
                    if time.time() - last_hb >= self.heartbeat_s:
                        self._heartbeats()
                        last_hb = time.time()
                    got = self._claim_if_free()
                    if down_since is not None:
                        self.log(f"coordinator back after {time.time() - down_since:.1f} s")
                    down_since, tries = None, 0
                except P.NoReply:
                    if down_since is None:
                        down_since = time.time()
                        self.log("coordinator not answering; keeping jobs and retrying")
                    self.registered = False
                    if idle_too_long():
                        break
                    tries += 1
                    self.stop.wait(P.backoff(tries, base=0.1, cap=2.0))
                    continue
                except P.AuthenticationError as e:
                    raise SystemExit(str(e)) from None
                except P.ProtocolError as e:
                    self.log(f"protocol error: {e}")
                    tries += 1
                    self.stop.wait(P.backoff(tries, base=0.1, cap=2.0))
                    continue
                if got or self.running or self.reports:
                    idle_since = time.time()
                if got:
                    continue
                if idle_too_long():
                    break
                self._idle(self.poll_s)
        finally:
            self.close()
        return 0

    def _free(self) -> dict[str, int] | None:
        """The cpu/gpu this worker can offer now, or None if a slot is not free."""
        cpu = self.slots - sum(rj.cpu for rj in self.running.values())
        if cpu <= 0 or len(self.running) >= self.slots:
            return None
        return {"cpu": cpu, "gpu": self.gpus - sum(rj.gpu for rj in self.running.values())}

    def _claim_if_free(self) -> bool:
        if (free := self._free()) is None:
            return False
        h, _ = self._rpc("claim", {"resources": free})
        if not h.get("ok") or not h.get("job"):
            return False
        self._start(h["job"])
        return True

    def _start(self, job: dict[str, Any]) -> None:
        rj = RunningJob(job)
        self.running[rj.key] = rj
        self.stats["claimed"] += 1
        if not self._slot_threads:  # persistent slot threads: starting a thread per job costs ~1 ms
            self._slot_threads = [threading.Thread(target=self._slot_loop, name=f"slot-{i}", daemon=True)
                                  for i in range(self.slots)]
            for t in self._slot_threads:
                t.start()
        self._queue.put(rj)

    def _heartbeats(self) -> None:
        for rj in list(self.running.values()):
            if rj.outcome is not None:
                continue
            h, _ = self._rpc("heartbeat", {"key": rj.key, "attempt": rj.attempt, "progress": rj.progress,
                                           "message": rj.message})
            if h.get("ok") and not h.get("current"):
                if rj.proc is not None and rj.proc.poll() is not None:
                    continue  # already finished: its result goes out (and is ignored if stale)
                self.log(f"job {rj.job['id']} attempt {rj.attempt} is no longer ours; stopping it")
                self.stats["stale"] += 1
                rj.cancel()

    def _send_reports(self) -> None:
        for key, rj in list(self.running.items()):
            if rj.finished.is_set():
                del self.running[key]
                if rj.cancelled or rj.outcome is None:
                    continue
                state, error = rj.outcome
                hdr = {"key": rj.key, "attempt": rj.attempt}
                self.reports.append(("complete", hdr, rj) if state == "done" else
                                    ("fail", {**hdr, "error": error, "final": rj.final}, rj))
        while self.reports:
            name, hdr, rj = self.reports[0]
            free = self._free()  # if a slot is free, ask for the next job in the same round trip
            h, _ = self._rpc(name, {**hdr, "claim": free} if free else hdr)  # NoReply: keep the report, retry
            if not h.get("ok") and h.get("missing") and not self.shared_store:
                # the coordinator lost the upload (restarted mid-transfer): send it again
                P.upload_artifact(self.transport, self.store, hdr["key"], worker=self.worker_id, attempt=hdr["attempt"])
                h, _ = self._rpc(name, hdr)
            self.reports.popleft()
            if h.get("job"):
                self._start(h["job"])
            if not h.get("ok"):
                self.log(f"{name} {hdr['key'][:12]} refused: {h.get('error')}")
                continue
            if name == "complete":
                self.stats["done" if h.get("recorded") else "stale"] += 1
                t = time.perf_counter()  # one slot: time between two results minus the work = overhead
                if self._last_ack is not None:
                    self.dispatch_s.append(t - self._last_ack - rj.exec_s)
                self._last_ack = t
            else:
                self.stats["failed"] += 1

    # -- one job -----------------------------------------------------------------------------
    def _slot_loop(self) -> None:
        while True:
            rj = self._queue.get()
            if rj is None:
                return
            try:
                self._work(rj)
            finally:
                rj.finished.set()
                self._wake.set()

    def _work(self, rj: RunningJob) -> None:
        """Fetch the inputs, run the job, upload its artifact; the outcome lands in ``rj.outcome``."""
        job = rj.job
        try:
            if not self.shared_store:
                for stage, keys in job.get("inputs", {}).items():
                    for key in keys:
                        rj.message = f"fetching {stage}/{key[:12]}"
                        P.fetch_artifact(self.transport, self.store, key, stats=self.stats["fetch"])
            if not self.shared_store and rj.key not in self._computed and self.store.has(rj.key):
                # not computed here (an earlier process, or planted): never upload it as this job's result
                self.log(f"job {job['id']}: a local artifact of its key predates this worker; recomputing it")
                self.store.quarantine(rj.key)
            t0 = time.perf_counter()
            if self.isolation == "inprocess":
                def progress(fraction: float, message: str = "") -> None:
                    rj.progress, rj.message = float(fraction), str(message)

                execute_job(job, self.store, progress, threads=rj.cpu,
                            device="cpu" if self.device == "auto" else self.device)
                rc, err = 0, ""
            else:
                rc, err = self._run_child(rj)
            rj.exec_s = time.perf_counter() - t0
            if rj.cancelled:
                return
            if rc != 0:
                # seeded job, same inputs: a stage that raised or hung would do it again
                rj.final = rj.timed_out or rc == EXIT_STAGE_FAILED
                rj.outcome = ("failed", err or f"exit code {rc}")
                return
            self._computed.add(rj.key)
            if not self.shared_store:
                rj.message = "uploading"
                P.upload_artifact(self.transport, self.store, rj.key, worker=self.worker_id, attempt=rj.attempt)
            rj.outcome = ("done", "")
        except P.NoReply as e:
            rj.outcome = ("failed", f"transfer failed: {e}")
        except UnsafeCodeRoot as e:  # would be refused again, here
            rj.final, rj.outcome = True, ("failed", str(e))
        except Exception as e:  # noqa: BLE001 - report, never crash the worker
            rj.outcome = ("failed", f"{type(e).__name__}: {e}".splitlines()[0])

    def _run_child(self, rj: RunningJob) -> tuple[int, str]:
        return run_child(rj, self.store, self.device, self.log)


def _accepts_tcp(endpoint: str) -> bool:
    try:
        host, port = P.endpoint_host_port(endpoint)
        with socket.create_connection((host, port), timeout=1.0):
            return True
    except (OSError, ValueError):
        return False
