"""Planning a run (what is cached, what runs and why) and executing it with local processes.

``plan`` compares each job with the store and with the lock entry its last run left
(``locks/<stage>/<id>.json``, DVC-style) to say why it will run. ``run_local`` executes the
jobs that must run in subprocesses (``python -m workers.runner``), at most ``workers`` at once,
in dependency order; the zenoh coordinator (``workers.coordinator``) does the same across
machines.
"""
from __future__ import annotations

import json
import os
import selectors
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from storage.store import Store, write_json_atomic
from workers.pipeline import Job, Pipeline
from workers.runner import EXIT_CORRUPT_INPUT

LOCK_FORMAT = "hwm-lock/1"


@dataclass
class PlannedJob:
    job: Job
    reason: str  # cached | new | code changed | params changed | input changed | missing
    detail: str = ""

    @property
    def will_run(self) -> bool:
        return self.reason != "cached"


def _lock_entry(job: Job, profile: str) -> dict[str, Any]:
    return {"format": LOCK_FORMAT, "key": job.key, "id": job.id, "code_digest": job.code_digest,
            "params": job.params, "inputs": job.inputs, "profile": profile}


def read_lock(store: Store, job: Job) -> dict[str, Any] | None:
    try:
        return json.loads(store.lock_path(job.stage, job.id).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def write_lock(store: Store, job: Job, profile: str) -> None:
    entry = _lock_entry(job, profile)
    if read_lock(store, job) != entry:
        write_json_atomic(store.lock_path(job.stage, job.id), entry)


def ingest_files(pipeline: Pipeline, store: Store) -> None:
    """Store file-valued params (e.g. a hand-written trials file) as one-file artifacts."""
    for key, path in pipeline.file_inputs().items():
        if not store.has(key):
            tmp = store.new_tmp()
            (tmp / path.name).write_bytes(path.read_bytes())
            store.commit(key, tmp, {"stage": "@file", "id": f"@file:{path.name}", "params": {"source": str(path)}})


def plan(pipeline: Pipeline, store: Store) -> list[PlannedJob]:
    planned: list[PlannedJob] = []
    rerun: set[str] = set()
    for job in pipeline.jobs():
        upstream_runs = any(k in rerun for k in job.deps)
        if store.has(job.key):
            planned.append(PlannedJob(job, "cached"))
            continue
        rerun.add(job.key)
        lock = read_lock(store, job)
        if lock is None:
            planned.append(PlannedJob(job, "new"))
        elif lock.get("code_digest") != job.code_digest:
            planned.append(PlannedJob(job, "code changed", f"code digest {lock.get('code_digest', '')[:8]} -> {job.code_digest[:8]}"))
        elif lock.get("params") != job.params:
            old = lock.get("params") or {}
            changed = sorted(k for k in set(old) | set(job.params) if old.get(k) != job.params.get(k))
            planned.append(PlannedJob(job, "params changed", ", ".join(f"{k}: {old.get(k)!r} -> {job.params.get(k)!r}" for k in changed)))
        elif lock.get("inputs") != job.inputs or upstream_runs:
            changed = sorted(s for s in set(lock.get("inputs", {})) | set(job.inputs)
                             if lock.get("inputs", {}).get(s) != job.inputs.get(s))
            planned.append(PlannedJob(job, "input changed", ", ".join(changed)))
        else:
            planned.append(PlannedJob(job, "missing", "artifact absent or failed verification"))
    return planned


# --- local execution -------------------------------------------------------------------------

@dataclass
class JobOutcome:
    job: Job
    status: str  # done | failed | skipped
    duration_s: float = 0.0
    error: str = ""
    attempts: int = 0


@dataclass
class _Running:
    job: Job
    proc: subprocess.Popen
    started: float
    threads: int
    job_file: Path
    stderr_tail: list[str] = field(default_factory=list)
    fraction: float = 0.0
    message: str = ""
    buf: bytes = b""
    timed_out: bool = False


class Progress:
    """A tqdm bar (stage, job i/N, ETA) on a terminal; plain timestamped lines otherwise."""

    def __init__(self, total: int, enabled: bool | None = None):
        self.total = total
        self.done = 0
        self.tty = sys.stderr.isatty() if enabled is None else enabled
        self.bar = None
        if self.tty and total:
            from tqdm import tqdm
            self.bar = tqdm(total=total, unit="job", dynamic_ncols=True, file=sys.stderr)

    def log(self, msg: str) -> None:
        line = f"[{time.strftime('%H:%M:%S')}] {msg}"
        if self.bar is not None:
            self.bar.write(line, file=sys.stderr)
        else:
            print(line, file=sys.stderr, flush=True)

    def running(self, running: list[tuple[str, float, str]]) -> None:
        """Show (job id, fraction, message) of the running jobs on the bar."""
        if self.bar is not None and running:
            job_id, fraction, message = running[0]
            extra = f" +{len(running) - 1}" if len(running) > 1 else ""
            self.bar.set_description_str(f"{job_id} {fraction:4.0%} {message}"[:60] + extra)

    def finished(self, outcome: JobOutcome) -> None:
        self.done += 1
        if self.bar is not None:
            self.bar.update(1)
        self.log(f"{outcome.status:6s} {outcome.job.id} ({outcome.duration_s:.1f}s) {self.done}/{self.total}"
                 + (f": {outcome.error}" if outcome.error else ""))

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_local(pipeline: Pipeline, store: Store, workers: int | None = None, device: str = "auto",
              max_attempts: int = 2, progress: Progress | None = None) -> list[JobOutcome]:
    """Execute every job of ``pipeline`` that is not cached; return outcomes of those that ran."""
    cores = os.cpu_count() or 1
    workers = max(1, workers or cores)
    all_jobs = {j.key: j for j in pipeline.jobs()}
    todo = [p.job for p in plan(pipeline, store) if p.will_run]
    for job in all_jobs.values():
        if store.has(job.key):
            write_lock(store, job, pipeline.profile)
    progress = progress or Progress(len(todo))
    pending: dict[str, Job] = {j.key: j for j in todo}
    attempts: dict[str, int] = {}
    failed: dict[str, str] = {}
    outcomes: list[JobOutcome] = []
    running: dict[str, _Running] = {}
    sel = selectors.DefaultSelector()

    def blocked(job: Job) -> bool:
        return any(d in failed for d in job.deps)

    def ready(job: Job) -> bool:
        return all(store.has(d) and d not in pending and d not in running for d in job.deps)

    def start(job: Job) -> None:
        busy = sum(r.threads for r in running.values())
        n_ready = sum(1 for j in pending.values() if ready(j))
        threads = max(job.resources.get("cpu", 1), (cores - busy) // max(1, min(n_ready, workers - len(running))))
        threads = max(1, min(threads, cores))
        job_file = store.new_tmp() / "job.json"
        job_file.write_text(json.dumps(job.to_dict()))
        env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads), PYTHONUNBUFFERED="1")
        env["PYTHONPATH"] = os.pathsep.join([*job.code_roots, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        proc = subprocess.Popen([sys.executable, "-m", "workers.runner", str(job_file), "--store", str(store.root),
                                 "--threads", str(threads), "--device", device],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=str(job.code_roots[-1]) if job.code_roots else None)
        r = _Running(job, proc, time.time(), threads, job_file)
        running[job.key] = r
        os.set_blocking(proc.stdout.fileno(), False)
        os.set_blocking(proc.stderr.fileno(), False)
        sel.register(proc.stdout, selectors.EVENT_READ, (r, "out"))
        sel.register(proc.stderr, selectors.EVENT_READ, (r, "err"))
        attempts[job.key] = attempts.get(job.key, 0) + 1
        del pending[job.key]

    def read(r: _Running, stream: str) -> None:
        pipe = r.proc.stdout if stream == "out" else r.proc.stderr
        try:
            data = pipe.read()
        except (BlockingIOError, ValueError):
            return
        if not data:
            return
        if stream == "err":
            lines = data.decode(errors="replace").splitlines()
            r.stderr_tail = (r.stderr_tail + lines)[-30:]
            return
        r.buf += data
        *lines, r.buf = r.buf.split(b"\n")
        for line in lines:
            if line.startswith(b"PROGRESS "):
                try:
                    msg = json.loads(line[9:])
                    r.fraction, r.message = msg["fraction"], msg.get("message", "")
                except (json.JSONDecodeError, KeyError):
                    pass

    def finish(r: _Running) -> None:
        for f in (r.proc.stdout, r.proc.stderr):
            read(r, "out" if f is r.proc.stdout else "err")
            sel.unregister(f)
            f.close()
        del running[r.job.key]
        shutil.rmtree(r.job_file.parent, ignore_errors=True)
        rc = r.proc.returncode
        dur = time.time() - r.started
        err = next((ln[6:] for ln in reversed(r.stderr_tail) if ln.startswith("ERROR ")), "")
        if rc == 0 and store.has(r.job.key):
            write_lock(store, r.job, pipeline.profile)
            o = JobOutcome(r.job, "done", dur, attempts=attempts[r.job.key])
            outcomes.append(o)
            progress.finished(o)
            return
        if rc == EXIT_CORRUPT_INPUT and attempts[r.job.key] <= max_attempts:
            # an input failed verification and was quarantined: recompute it, then retry this job
            progress.log(f"corrupt input for {r.job.id}: {err}")
            for d in r.job.deps:
                if not store.has(d) and d in all_jobs and d not in pending and d not in running:
                    pending[d] = all_jobs[d]
                    progress.total += 1
            pending[r.job.key] = r.job
            return
        if r.timed_out:  # the same job would hang again: no retry
            from workers.worker import timeout_message

            failed[r.job.key] = timeout_message(r.job.to_dict())
            o = JobOutcome(r.job, "failed", dur, failed[r.job.key], attempts[r.job.key])
            outcomes.append(o)
            progress.finished(o)
            return
        if attempts[r.job.key] < max_attempts and rc < 0:  # killed by a signal: worth one more try
            progress.log(f"{r.job.id} was killed (signal {-rc}); retrying")
            pending[r.job.key] = r.job
            return
        failed[r.job.key] = err or f"exit code {rc}: " + " | ".join(r.stderr_tail[-3:])
        o = JobOutcome(r.job, "failed", dur, failed[r.job.key], attempts[r.job.key])
        outcomes.append(o)
        progress.finished(o)

    try:
        while pending or running:
            for job in list(pending.values()):
                if blocked(job):
                    del pending[job.key]
                    failed[job.key] = "an upstream job failed"
                    o = JobOutcome(job, "skipped", error="an upstream job failed")
                    outcomes.append(o)
                    progress.finished(o)
            for job in list(pending.values()):
                if len(running) >= workers:
                    break
                if ready(job):
                    start(job)
            if not running:
                if pending:  # nothing can start: inputs vanished outside a dependency we know
                    for job in list(pending.values()):
                        failed[job.key] = "inputs missing from the store and not produced by this pipeline"
                        o = JobOutcome(job, "failed", error=failed[job.key])
                        outcomes.append(o)
                        progress.finished(o)
                        del pending[job.key]
                break
            for sk, _ in sel.select(timeout=0.2):
                r, stream = sk.data
                read(r, stream)
            for r in list(running.values()):
                if r.job.timeout_s and not r.timed_out and time.time() - r.started > r.job.timeout_s:
                    r.timed_out = True
                    r.proc.kill()
                if r.proc.poll() is not None:
                    finish(r)
            progress.running([(r.job.id, r.fraction, r.message) for r in running.values()])
    finally:
        for r in running.values():
            r.proc.kill()
        progress.close()
    return outcomes
