"""``hwm run``: one executor for every run. A coordinator in this process serves the planned jobs
from the Scheduler; workers pull them, run each in a child process and report back.

Local or remote only changes the handle (Luigi's lesson): ``executor="local"`` is one worker
thread in this process that calls the coordinator's handlers directly (``protocol.LocalTransport``,
no network); ``executor="zenoh"`` starts a zenoh router and local worker processes, and workers
on other machines may join. Either way the Scheduler's SQLite state decides what runs next,
what is retried and what failed, and the outcomes below are read from it.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from storage.store import Store
from workers import protocol as P
from workers.codedigest import REPO_ROOT
from workers.coordinator import Coordinator, CoordinatorError, pick_port, read_auth_dictionary
from workers.engine import JobOutcome, Progress, plan, write_lock
from workers.pipeline import Job
from workers.jobdb import outcome_of
from workers.scheduler import Scheduler
from workers.worker import EXIT_REFUSED, Worker


def spawn_worker(port: int, *, slots: int = 1, device: str = "auto", extra: list[str] | None = None,
                 env: dict[str, str] | None = None, log_file=None, code_digest: str | None = None, gpus: int = 0,
                 host: str = "127.0.0.1", token: bytes | None = None, proto: str = "tcp",
                 tls_ca: str | None = None) -> subprocess.Popen:
    """A local zenoh worker on the coordinator's store, in a fresh interpreter (never fork: zenoh
    sessions are not fork-safe).

    ``code_digest``: the coordinator's, for a worker started from the coordinator's own checkout
    (so that files edited while a long run goes on do not lock out its own local workers).
    """
    env = dict(env or {})
    if code_digest:
        env["HWM_CODE_DIGEST"] = code_digest
    if token is not None:  # the environment of a process is readable by its owner only
        env["HWM_RUN_TOKEN"] = token.hex()
    cmd = [sys.executable, "-m", "workers.worker_main", "--connect", f"{proto}/{host}:{port}", "--slots", str(slots),
           "--gpus", str(gpus), "--device", device, "--parent-pid", str(os.getpid()), "--shared-store",
           *(["--tls-ca", tls_ca] if tls_ca else []), *(extra or [])]
    return subprocess.Popen(cmd, cwd=REPO_ROOT, stdin=subprocess.DEVNULL, stdout=log_file, stderr=log_file,
                            env={**os.environ, "PYTHONPATH": str(REPO_ROOT), **env})


def stop_workers(procs, timeout: float = 5.0) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    deadline = time.time() + timeout
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.time()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


class ThreadWorker(Worker):
    """The local executor's worker: a ``Worker`` on a thread of this process, talking to the
    coordinator through its handlers. Looks like a ``Popen`` to the run loop (poll, terminate)."""

    def __init__(self, coord: Coordinator, *, slots: int, gpus: int, device: str, log):
        super().__init__("inprocess", slots=slots, gpus=gpus, store=coord.store, shared_store=True, log=log,
                         code_digest=coord.code_digest, device=device,
                         transport=P.LocalTransport(coord.handlers(), coord.token))
        self.returncode: int | None = None
        self.pid = os.getpid()
        self.thread = threading.Thread(target=self._thread, name="local-worker", daemon=True)
        self.thread.start()

    def _thread(self) -> None:
        try:
            self.returncode = self.run()
        except SystemExit as e:  # refused by the coordinator
            self.log(f"error: {e.code}")
            self.returncode = EXIT_REFUSED
        except Exception as e:  # noqa: BLE001 - the run loop reports it and stops waiting
            self.log(f"local worker crashed: {type(e).__name__}: {e}")
            self.returncode = 1

    def poll(self) -> int | None:
        return None if self.thread.is_alive() else (self.returncode if self.returncode is not None else 1)

    def wait(self, timeout: float | None = None) -> int | None:
        self.thread.join(timeout)
        if self.thread.is_alive():
            raise subprocess.TimeoutExpired("local worker", timeout or 0)
        return self.poll()

    terminate = kill = Worker.shutdown


def _todo(pipeline_or_jobs, store: Store) -> tuple[Any, list[Job]]:
    """(pipeline or None, the jobs that must run). A pipeline's cached jobs get their lock entry."""
    if hasattr(pipeline_or_jobs, "jobs"):
        pipeline = pipeline_or_jobs
        for job in pipeline.jobs():
            if store.has(job.key):
                write_lock(store, job, pipeline.profile)
        return pipeline, [p.job for p in plan(pipeline, store) if p.will_run]
    jobs = [j if isinstance(j, Job) else Job.from_dict(j) for j in pipeline_or_jobs]
    return None, [j for j in jobs if not store.has(j.key)]


def fit_to_workers(todo: list[Job], largest: int, say) -> list[Job]:
    """Jobs asking for more cpu slots than the largest worker has get that worker's slots (one
    line says so); otherwise they would wait forever after every other job ran."""
    big = [j for j in todo if int(j.resources.get("cpu", 1)) > largest]
    if not big:
        return todo
    asks = sorted({int(j.resources.get("cpu", 1)) for j in big})
    say(f"{len(big)} jobs ask for {'/'.join(map(str, asks))} cpu slots and the largest worker has {largest}: "
        f"running them with {largest} (e.g. {big[0].id}; without --workers, one worker gets a slot per core)")
    fit = {j.key: replace(j, resources={**j.resources, "cpu": largest}) for j in big}
    return [fit.get(j.key, j) for j in todo]


def _queue(sched: Scheduler, todo: list[Job], say) -> None:
    stale = sched.drop_superseded(j.to_dict() for j in todo)
    if stale:
        say(f"dropped {len(stale)} unfinished jobs of an earlier run whose code or params changed since: "
            f"{', '.join(stale[:5])}{' ...' if len(stale) > 5 else ''}")
    sched.add_jobs(j.to_dict() for j in todo)
    sched.plan_only(j.key for j in todo)  # never an interrupted run's other jobs (issue 29, item 6)
    for j in todo:  # recorded done earlier but the artifact is gone (gc, quarantined): redo
        rec = sched.job(j.key)
        if rec and rec["state"] in ("done", "failed"):
            sched.reset(j.key)


def execute(pipeline_or_jobs, store: Store, *, executor: str = "zenoh", workers: int | None = None,
            slots: int = 1, port: int | None = P.DEFAULT_PORT, device: str = "auto", lease_s: float = 30.0,
            max_attempts: int = 3, progress_every_s: float = 20.0, stuck_s: float = 30.0,
            listen_host: str = "127.0.0.1", allow_remote: bool = False, auth_dictionary: Path | None = None,
            tls: dict[str, str] | None = None, tls_ca: str | None = None, log=None) -> list[JobOutcome]:
    """Run every job of a ``Pipeline`` that ``engine.plan`` says must run (writing lock entries),
    or the given job dicts that are not in the store. Returns one outcome per job that had to run.

    ``executor="zenoh"``: ``workers`` local worker processes of ``slots`` slots each; a
    ``listen_host`` other than loopback needs ``allow_remote`` and ``auth_dictionary`` or ``tls``.
    ``executor="local"``: one in-process worker with ``workers * slots`` slots, no network.
    ``port=None``: a free port for a loopback run (said in the first line), 7447 with ``allow_remote``.
    """
    if executor not in ("zenoh", "local"):
        raise CoordinatorError(f"unknown executor {executor!r}: use zenoh or local")
    if executor == "zenoh" and tls and not tls_ca:
        raise CoordinatorError("a TLS run needs --tls-ca (the CA that signed --tls-cert): its own workers "
                               "verify the coordinator with it")
    pipeline, todo = _todo(pipeline_or_jobs, store)
    progress = Progress(len(todo))
    say = log or progress.log
    if not todo:
        progress.close()
        return []
    if executor == "zenoh":
        port, picked = pick_port(listen_host, port, allow_remote)
        if picked:
            say(f"coordinator port {port} (a free one: none was given; choose with --port or make PORT=)")
    workers = max(1, workers or os.cpu_count() or 1)
    if not allow_remote:  # nobody bigger can join: the largest local worker runs what asks for more
        todo = fit_to_workers(todo, workers * slots if executor == "local" else slots, say)
    sched = Scheduler.for_store(store, lease_s=lease_s, max_attempts=max_attempts)
    _queue(sched, todo, say)
    coord = Coordinator(store, sched, f"{'tls' if tls else 'tcp'}/{listen_host}:{port}", allow_remote=allow_remote,
                        auth_dictionary=auth_dictionary, tls=tls, log=say)
    gpus = 1 if device != "cpu" and Path("/dev/nvidia0").exists() else 0  # no torch import here
    procs: list[Any] = []
    stop = threading.Event()
    old = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        if executor == "local":  # one worker in this process, with every slot
            workers, slots = 1, workers * slots
            coord.start_inprocess()
            start = lambda i: ThreadWorker(coord, slots=slots, gpus=gpus, device=device, log=say)  # noqa: E731
        else:
            coord.start()
            start = _zenoh_starter(coord, port, slots, device, gpus, listen_host, tls, tls_ca, auth_dictionary)
        procs = [start(i) for i in range(workers)]
        say(f"coordinator {'in this process' if executor == 'local' else 'on ' + coord.listen}: {len(todo)} jobs, "
            f"{workers} local workers × {slots} slots")
        _watch(sched, todo, procs, start, progress, say, stop, progress_every_s, stuck_s)
    finally:
        stop_workers(procs)
        coord.close()
        signal.signal(signal.SIGTERM, old)
        progress.close()
    outcomes = [_outcome(job, sched.job(job.key) or {}, interrupted=stop.is_set()) for job in todo]
    if pipeline is not None:
        for o in outcomes:
            if o.status == "done":
                write_lock(store, o.job, pipeline.profile)
    sched.close()
    return outcomes


def _zenoh_starter(coord, port, slots, device, gpus, listen_host, tls, tls_ca, auth_dictionary):
    wkw: dict[str, Any] = {"device": device, "code_digest": coord.code_digest, "host": listen_host,
                           "token": coord.token, "slots": slots}
    if tls:  # the run's own transport: the listener speaks TLS only; workers verify it with tls_ca
        wkw.update(proto="tls", tls_ca=str(tls_ca))
    if auth_dictionary is not None:  # local workers log in as the dictionary's first user
        user, pw = read_auth_dictionary(auth_dictionary)[0]
        wkw.update(extra=["--user", user], env={"HWM_ZENOH_PASSWORD": pw})
    return lambda i: spawn_worker(port, gpus=gpus if i == 0 else 0, **wkw)


def _outcome(job: Job, rec: dict, interrupted: bool = False) -> JobOutcome:
    """A job's outcome from its scheduler row; one not finished when SIGTERM stopped the run was
    interrupted (it stays in the scheduler db and runs when the same command runs again)."""
    status = outcome_of(rec)
    if status == "running" and interrupted:
        return JobOutcome(job, "interrupted", 0.0, "stopped by SIGTERM before it finished")
    dur = (rec.get("finished_at") or 0) - (rec.get("started_at") or rec.get("finished_at") or 0)
    return JobOutcome(job, status, dur, "" if status == "done" else (rec.get("error") or rec.get("state") or ""))


def _watch(sched, todo, procs, start, progress, say, stop, progress_every_s, stuck_s) -> None:
    """Until every job is done or failed: print progress, replace dead local workers, give up
    (with a hint) when nothing runs and nobody takes the waiting jobs."""
    keys = {j.key: j for j in todo}
    seen: set[str] = set()
    last_print, respawns, given_up = 0.0, 0, set()
    last_mark, last_change = None, time.time()
    while not stop.wait(0.2):
        rows = [j for j in sched.jobs() if j["key"] in keys]
        for j in rows:
            if outcome_of(j) != "running" and j["key"] not in seen:
                seen.add(j["key"])
                progress.finished(_outcome(keys[j["key"]], j))
        if len(seen) == len(keys):
            return
        if time.time() - last_print > (1.0 if progress.tty else progress_every_s):
            _print_progress(rows, len(keys), progress, say)
            last_print = time.time()
        for i, p in enumerate(procs):  # a local worker that died is replaced (a few times)
            if p.poll() is not None and i not in given_up:
                if p.returncode == EXIT_REFUSED or respawns >= 2 * len(procs):
                    say(f"local worker {p.pid} exited with {p.returncode}; not restarting it")
                    given_up.add(i)
                    continue
                respawns += 1
                say(f"local worker {p.pid} exited with {p.returncode}; starting another")
                procs[i] = start(i)
        st = sched.status()
        if (st["done"], st["failed"], st["running"]) != last_mark:
            last_mark, last_change = (st["done"], st["failed"], st["running"]), time.time()
        if st["running"] == 0 and time.time() - last_change > stuck_s:
            say(_stuck_hint(sched, keys, procs, st))
            return


def _print_progress(rows, total, progress, say) -> None:
    running = [j for j in rows if j["state"] == "running"]
    if progress.tty:
        progress.running([(j["id"], j["progress"] or 0.0, j["message"] or "") for j in running])
        return
    n_done = sum(j["state"] == "done" for j in rows)
    n_failed = sum(j["state"] == "failed" for j in rows)
    now_running = "; ".join(f"{j['id']} {100 * (j['progress'] or 0):.0f}% {j['message'] or ''}".rstrip()
                            for j in running)
    say(f"{n_done}/{total} done, {n_failed} failed, {len(running)} running" + (f": {now_running}" if now_running else ""))


def _stuck_hint(sched, keys, procs, st) -> str:
    alive = sum(p.poll() is None for p in procs)
    pending = [j for j in sched.jobs() if j["key"] in keys and j["state"] == "pending"]
    st = {**st, "pending": len(pending)}  # this run's: rows of other runs are not handed out
    need = max(pending, key=lambda j: (j["gpu"], j["cpu"]), default=None)
    hint = (f"e.g. {need['id']} needs {need['cpu']} cpu slots and {need['gpu']} gpus: start "
            f"`hwm worker --slots {need['cpu']}{' --gpus ' + str(need['gpu']) if need['gpu'] else ''}`"
            " or run without --workers") if need else "check the workers' logs"
    return (f"nothing is running and no worker takes the {st['pending']} waiting jobs "
            f"({alive} local workers alive; {hint})")
