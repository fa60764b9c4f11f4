"""Planning a run: what is cached, what runs and why.

``plan`` compares each job with the store and with the lock entry its last run left
(``locks/<stage>/<id>.json``, DVC-style) to say why it will run; ``workers.execute`` runs what
it says must run and records the lock entries. ``Progress`` is how a run shows itself.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from typing import Any

from storage.store import Store, write_json_atomic
from workers.pipeline import Job, Pipeline

LOCK_FORMAT = "hwm-lock/1"


@dataclass
class PlannedJob:
    job: Job
    reason: str  # cached | new | code changed | params changed | input changed | missing
    detail: str = ""

    @property
    def will_run(self) -> bool:
        return self.reason != "cached"


def read_lock(store: Store, job: Job) -> dict[str, Any] | None:
    try:
        return json.loads(store.lock_path(job.stage, job.id).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def write_lock(store: Store, job: Job, profile: str) -> None:
    entry = {"format": LOCK_FORMAT, "key": job.key, "id": job.id, "code_digest": job.code_digest,
             "params": job.params, "inputs": job.inputs, "profile": profile}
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
    status: str  # done | failed | skipped | interrupted (the run was stopped first)
    duration_s: float = 0.0
    error: str = ""


class Progress:
    """A tqdm bar (stage, job i/N, ETA) on a terminal; plain timestamped lines otherwise."""

    def __init__(self, total: int, enabled: bool | None = None):
        self.total, self.done, self.bar = total, 0, None
        self.tty = sys.stderr.isatty() if enabled is None else enabled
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
