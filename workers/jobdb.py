"""The run's job database, below the scheduler: its SQLite schema, its private files, and the
plain functions that read its rows (a job's outcome, its resources, a worker's liveness)."""
from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import Any

DB_NAME = "scheduler.sqlite"

SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    key TEXT PRIMARY KEY,
    seq INTEGER NOT NULL,              -- topological order of add_jobs
    id TEXT NOT NULL,
    stage TEXT NOT NULL,
    spec TEXT NOT NULL,                -- the job dict (JSON) handed to workers
    deps TEXT NOT NULL,                -- JSON list of upstream keys
    cpu INTEGER NOT NULL,
    gpu INTEGER NOT NULL,
    state TEXT NOT NULL,               -- pending | running | done | failed
    attempt INTEGER NOT NULL DEFAULT 0,-- number of the current/last attempt (1-based)
    worker TEXT,
    lease_until REAL,
    progress REAL,
    message TEXT,
    last_error TEXT,
    added_at REAL NOT NULL,
    started_at REAL,
    finished_at REAL
);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs(state, seq);
CREATE TABLE IF NOT EXISTS attempts (
    key TEXT NOT NULL,
    attempt INTEGER NOT NULL,
    worker TEXT NOT NULL,
    started_at REAL NOT NULL,
    ended_at REAL,
    outcome TEXT,                      -- done | failed | lost | expired | requeued | stale
    error TEXT,
    PRIMARY KEY (key, attempt)
);
CREATE TABLE IF NOT EXISTS workers (
    worker TEXT PRIMARY KEY,
    info TEXT NOT NULL,                -- JSON: host, slots, resources, code digest, pid
    joined_at REAL NOT NULL,
    last_seen REAL NOT NULL,
    alive INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS meta (name TEXT PRIMARY KEY, value TEXT NOT NULL);
"""


def local_process_gone(info: dict[str, Any]) -> bool:
    """A worker of this host whose process no longer exists is dead; of other hosts nothing is known."""
    pid = info.get("pid")
    if info.get("host") != socket.gethostname() or not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # exists, another user's
        pass
    return False


def outcome_of(rec: dict[str, Any]) -> str:
    """done | failed | skipped | running (not finished yet) of a ``Scheduler.job`` row. A job that
    failed without ever being attempted was skipped: an upstream job failed (``_fail_dependants``)."""
    if rec.get("state") == "done":
        return "done"
    if rec.get("state") == "failed":
        return "failed" if rec.get("attempt") else "skipped"
    return "running"


def job_resources(job: dict[str, Any]) -> tuple[int, int]:
    """(cpu, gpu) a job dict asks for."""
    r = job.get("resources") or {}
    return int(r.get("cpu", 1)), int(r.get("gpu", 0))


def private_db_files(db_path: Path) -> None:
    """The database (jobs' params, workers' hosts) readable by its owner only: created 0600, and
    SQLite gives its -wal and -shm files the database's mode; older ones are tightened."""
    os.close(os.open(db_path, os.O_RDWR | os.O_CREAT, 0o600))
    for p in (db_path, Path(f"{db_path}-wal"), Path(f"{db_path}-shm")):
        try:
            if p.stat().st_mode & 0o077:
                os.chmod(p, 0o600)
        except FileNotFoundError:
            pass
