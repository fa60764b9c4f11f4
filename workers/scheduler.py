"""The scheduler: durable state of one run (jobs, attempts, leases, workers) in SQLite (WAL).

It only keeps state and answers questions; workers ask it for work (Luigi's scheduler/worker
split). The same class serves in-process (tests, ``hwm status``) and behind the zenoh
coordinator, which calls these methods from its queryable callbacks.

Job states:

    pending --claim--> running --complete--> done
       ^                  |
       +-- fail / lease expired / worker lost (attempts < max_attempts)
                          |
                          +--> failed (attempts exhausted; its dependants fail too)

Exactly-once: ``complete`` flips ``running -> done`` only for the current attempt, inside one
transaction. A late, duplicate or stale-attempt result is acknowledged (no error) and ignored.

Restart: a new ``Scheduler`` on the same database keeps ``done`` jobs done and gives ``running``
jobs a fresh lease, so their workers can reconcile by heartbeating; if nobody heartbeats, the
lease expires and the job is re-queued.
"""
from __future__ import annotations

import json
import sqlite3
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterable

from workers.jobdb import DB_NAME, SCHEMA, job_resources, local_process_gone, private_db_files


def _as_dict(job) -> dict[str, Any]:
    return job.to_dict() if hasattr(job, "to_dict") else dict(job)


class SchedulerError(RuntimeError):
    """The job database cannot be used; the message is one line naming the cause and the fix."""


class Scheduler:
    """Durable job table. Thread-safe (one connection behind a lock)."""

    def __init__(self, db_path: Path | str, *, lease_s: float = 30.0, max_attempts: int = 3, clock=time.time,
                 readonly: bool = False, is_dead=None):
        self.db_path = Path(db_path)
        self.db_path.parent.mkdir(parents=True, exist_ok=True)
        self.lease_s, self.max_attempts, self.clock = lease_s, max_attempts, clock
        self.is_dead = is_dead or local_process_gone  # (worker info) -> True if that worker is known dead
        # keys this run planned (``plan_only``): rows of other runs wait in the database for a run
        # that plans them; None = every row (a coordinator serving a job file)
        self.planned: frozenset[str] | None = None
        self._lock = threading.RLock()
        if readonly:  # another process (``hwm status``) looking at a live run: never write
            self._db = sqlite3.connect(f"file:{self.db_path}?mode=ro", uri=True, check_same_thread=False,
                                       isolation_level=None, timeout=30)
            return
        private_db_files(self.db_path)
        try:
            self._db = sqlite3.connect(self.db_path, check_same_thread=False, isolation_level=None, timeout=30)
            self._db.execute("PRAGMA journal_mode=WAL")
            # NORMAL in WAL mode: a commit survives a crash of this process (what kill -9 tests);
            # only a power cut can lose the last transactions, and those jobs are simply redone.
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.executescript(SCHEMA)
            self._recover()
        except sqlite3.DatabaseError as e:
            if "locked" in str(e) or "full" in str(e):
                raise SchedulerError(f"scheduler database {self.db_path}: {e}; "
                                     + ("free disk space" if "full" in str(e) else "is another hwm run using this store?")) from None
            raise SchedulerError(f"scheduler database {self.db_path} is unreadable ({e}); move it away and rerun: "
                                 f"finished artifacts stay in the store and are not redone") from None

    @classmethod
    def for_store(cls, store, **kw) -> "Scheduler":
        return cls(Path(store.state_dir()) / DB_NAME, **kw)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    @contextmanager
    def _tx(self):
        """``BEGIN IMMEDIATE ... COMMIT`` under the scheduler's lock (rollback on error)."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    def _recover(self) -> None:
        """On (re)start: running jobs get a fresh lease so live workers can reconcile, except the
        jobs of workers known dead (a process of this host that no longer exists): those are
        re-queued at once instead of after a lease."""
        now = self.clock()
        with self._tx() as db:
            db.execute("UPDATE jobs SET lease_until=? WHERE state='running'", (now + self.lease_s,))
            rows = db.execute("SELECT j.key, j.attempt, j.worker, w.info FROM jobs j JOIN workers w ON j.worker = w.worker"
                              " WHERE j.state='running'").fetchall()
            for key, attempt, worker, info in rows:
                if self.is_dead(json.loads(info)):
                    self._requeue(db, key, attempt, "lost", f"worker {worker} died while the coordinator was down", now)
            db.execute("UPDATE workers SET alive=0")

    # -- jobs --------------------------------------------------------------------------------
    def add_jobs(self, jobs: Iterable[dict[str, Any]]) -> int:
        """Add jobs (dicts, topological order). Known keys keep their state. Returns # new.

        A dep that is not a job here counts as satisfied: the caller adds only jobs that must
        run, and their cached inputs are already in the store.
        """
        now = self.clock()
        added = 0
        with self._tx() as db:
            (seq,) = db.execute("SELECT COALESCE(MAX(seq), 0) FROM jobs").fetchone()
            for job in map(_as_dict, jobs):
                seq += 1
                spec = json.dumps(job, sort_keys=True)
                cur = db.execute("INSERT OR IGNORE INTO jobs (key, seq, id, stage, spec, deps, cpu, gpu, state, added_at)"
                                 " VALUES (?, ?, ?, ?, ?, ?, ?, ?, 'pending', ?)",
                                 (job["key"], seq, job.get("id", job["key"][:12]), job.get("stage", "?"), spec,
                                  json.dumps(list(job.get("deps", []))), *job_resources(job), now))
                added += cur.rowcount
                if not cur.rowcount:  # a waiting row of the same key runs the spec planned now, not an older one
                    db.execute("UPDATE jobs SET spec=?, cpu=?, gpu=? WHERE key=? AND state='pending'",
                               (spec, *job_resources(job), job["key"]))
        return added

    def plan_only(self, keys: Iterable[str]) -> None:
        """Hand out only these jobs: an interrupted run's other jobs (another FAMILY, another
        profile) stay pending here until a run plans them again."""
        self.planned = frozenset(keys)

    def claim(self, worker_id: str, resources: dict[str, int] | None = None) -> dict[str, Any] | None:
        """Hand ``worker_id`` the first ready job that fits ``resources`` (its free cpu/gpu),
        among the planned keys when ``plan_only`` was called.

        Returns the job dict plus ``attempt`` and ``lease_s``, or None if nothing is ready.
        """
        resources = resources or {}
        free_cpu, free_gpu = int(resources.get("cpu", 1)), int(resources.get("gpu", 0))
        now = self.clock()
        with self._tx() as db:
            blocking = None  # keys not done yet: looked up once, and only when a candidate has deps
            rows = db.execute("SELECT key, spec, deps, attempt FROM jobs WHERE state='pending' AND cpu<=? AND gpu<=?"
                              " ORDER BY seq", (free_cpu, free_gpu)).fetchall()
            planned = self.planned
            for key, spec, deps, attempt in rows:
                if planned is not None and key not in planned:
                    continue
                deps = json.loads(deps)
                if deps and blocking is None:
                    blocking = self._blocking_keys(db)
                # a dep this run did not plan is in the store (plan skips only cached jobs)
                if any(d in blocking and (planned is None or d in planned) for d in deps):
                    continue
                attempt += 1
                db.execute("UPDATE jobs SET state='running', attempt=?, worker=?, lease_until=?, progress=0, message='',"
                           " started_at=? WHERE key=?", (attempt, worker_id, now + self.lease_s, now, key))
                db.execute("INSERT OR REPLACE INTO attempts (key, attempt, worker, started_at) VALUES (?, ?, ?, ?)",
                           (key, attempt, worker_id, now))
                self._touch(db, worker_id, now)
                return {**json.loads(spec), "attempt": attempt, "lease_s": self.lease_s}
        return None

    @staticmethod
    def _blocking_keys(db) -> set[str]:
        """Keys of jobs that are not done yet (a dep among them blocks its dependant)."""
        return {k for (k,) in db.execute("SELECT key FROM jobs WHERE state!='done'")}

    def _current(self, db, key: str, worker_id: str, attempt: int | None = None) -> bool:
        """``worker_id`` holds the lease of job ``key`` (of that attempt, if given)."""
        row = db.execute("SELECT state, attempt, worker FROM jobs WHERE key=?", (key,)).fetchone()
        return row is not None and row[0] == "running" and attempt in (None, row[1]) and row[2] == worker_id

    def drop_superseded(self, jobs: Iterable[dict[str, Any]]) -> list[str]:
        """Delete unfinished rows that have the id of a planned job but another key: a stage whose
        code or params changed since a run was killed. Left in place, a worker would claim such a
        row and run the edited code under the old key (issue 14, case 5). Rows of other pipelines
        (other ids) and finished rows stay. Returns the dropped job ids."""
        planned = {job.get("id", job["key"][:12]): job["key"] for job in map(_as_dict, jobs)}
        dropped = []
        with self._tx() as db:
            for key, job_id in db.execute("SELECT key, id FROM jobs WHERE state != 'done'").fetchall():
                if job_id in planned and planned[job_id] != key:
                    db.execute("DELETE FROM jobs WHERE key=?", (key,))
                    dropped.append(job_id)
        return dropped

    def holds(self, worker_id: str, key: str, attempt: int | None = None) -> bool:
        """True while ``worker_id`` holds the lease of job ``key`` (running, assigned to it; that
        attempt, if given)."""
        with self._lock:
            return self._current(self._db, key, worker_id, attempt)

    def heartbeat(self, worker_id: str, key: str, attempt: int, progress: float = 0.0, message: str = "") -> bool:
        """Renew the lease of a running attempt. False: the attempt is stale (stop working on it)."""
        now = self.clock()
        with self._tx() as db:
            self._touch(db, worker_id, now)
            if not self._current(db, key, worker_id, attempt):
                return False
            db.execute("UPDATE jobs SET lease_until=?, progress=?, message=? WHERE key=?",
                       (now + self.lease_s, float(progress), str(message)[:200], key))
            return True

    def complete(self, worker_id: str, key: str, attempt: int) -> bool:
        """Record the result of an attempt. True exactly once per key; stale/duplicate -> False."""
        now = self.clock()
        with self._tx() as db:
            self._touch(db, worker_id, now)
            if not self._current(db, key, worker_id, attempt):
                db.execute("UPDATE attempts SET outcome=COALESCE(outcome, 'stale'), ended_at=COALESCE(ended_at, ?)"
                           " WHERE key=? AND attempt=?", (now, key, attempt))
                return False
            db.execute("UPDATE jobs SET state='done', progress=1, lease_until=NULL, finished_at=? WHERE key=?", (now, key))
            db.execute("UPDATE attempts SET outcome='done', ended_at=? WHERE key=? AND attempt=?", (now, key, attempt))
            return True

    def fail(self, worker_id: str, key: str, attempt: int, error: str, final: bool = False) -> bool:
        """An attempt failed: re-queue it, or mark it failed after ``max_attempts`` (at once if
        ``final``: it would fail the same way again, e.g. it hit its timeout). False if stale."""
        now = self.clock()
        with self._tx() as db:
            self._touch(db, worker_id, now)
            if not self._current(db, key, worker_id, attempt):
                return False
            self._requeue(db, key, attempt, "failed", error, now, final)
            return True

    def _requeue(self, db, key: str, attempt: int, outcome: str, error: str, now: float, final: bool = False) -> None:
        db.execute("UPDATE attempts SET outcome=?, error=?, ended_at=? WHERE key=? AND attempt=?",
                   (outcome, error, now, key, attempt))
        if attempt >= self.max_attempts or final:
            db.execute("UPDATE jobs SET state='failed', last_error=?, lease_until=NULL, finished_at=? WHERE key=?",
                       (error, now, key))
            self._fail_dependants(db, key, now)
        else:
            db.execute("UPDATE jobs SET state='pending', last_error=?, worker=NULL, lease_until=NULL WHERE key=?",
                       (error, key))

    def _fail_dependants(self, db, key: str, now: float) -> None:
        todo = [key]
        rows = db.execute("SELECT key, id, deps FROM jobs WHERE state='pending'").fetchall()
        while todo:
            bad = todo.pop()
            (bad_id,) = db.execute("SELECT id FROM jobs WHERE key=?", (bad,)).fetchone()
            for k, _id, deps in rows:
                if bad in json.loads(deps):
                    cur = db.execute("UPDATE jobs SET state='failed', last_error=?, finished_at=? WHERE key=? AND "
                                     "state='pending'", (f"upstream job {bad_id} failed", now, k))
                    if cur.rowcount:
                        todo.append(k)

    def worker_lost(self, worker_id: str, reason: str = "worker lost") -> list[str]:
        """The worker is gone (liveliness token deleted): re-queue its running jobs."""
        now = self.clock()
        with self._tx() as db:
            db.execute("UPDATE workers SET alive=0 WHERE worker=?", (worker_id,))
            rows = db.execute("SELECT key, attempt FROM jobs WHERE state='running' AND worker=?", (worker_id,)).fetchall()
            for key, attempt in rows:
                self._requeue(db, key, attempt, "lost", f"{reason}: {worker_id}", now)
        return [k for k, _ in rows]

    def expire_leases(self, now: float | None = None) -> list[str]:
        """Re-queue running jobs whose lease ran out (no heartbeat: a hung or stopped worker)."""
        now = self.clock() if now is None else now
        with self._tx() as db:
            rows = db.execute("SELECT key, attempt, worker FROM jobs WHERE state='running' AND lease_until<?",
                              (now,)).fetchall()
            for key, attempt, worker in rows:
                self._requeue(db, key, attempt, "expired", f"lease expired (no heartbeat from {worker})", now)
        return [k for k, _, _ in rows]

    def mark_done(self, key: str) -> None:
        """Record a job found complete in the store (e.g. committed before a coordinator crash)."""
        now = self.clock()
        with self._tx() as db:
            row = db.execute("SELECT attempt FROM jobs WHERE key=? AND state!='done'", (key,)).fetchone()
            if row is None:
                return
            db.execute("UPDATE jobs SET state='done', progress=1, lease_until=NULL, finished_at=COALESCE(finished_at, ?)"
                       " WHERE key=?", (now, key))
            # the attempt that committed it is the result (its own report will then be a duplicate)
            db.execute("UPDATE attempts SET outcome='done', error='reconciled from the store', ended_at=?"
                       " WHERE key=? AND attempt=? AND outcome IS NULL", (now, key, row[0]))

    def reset(self, key: str) -> None:
        """Run a job again (its artifact vanished from the store, e.g. quarantined as corrupt); it
        joins the planned keys: a cached input found corrupt mid-run is this run's job now."""
        if self.planned is not None:
            self.planned = self.planned | {key}
        with self._tx() as db:
            db.execute("UPDATE jobs SET state='pending', attempt=0, worker=NULL, lease_until=NULL, finished_at=NULL,"
                       " last_error=NULL WHERE key=? AND state IN ('done', 'failed')", (key,))

    # -- workers -----------------------------------------------------------------------------
    def register_worker(self, worker_id: str, info: dict[str, Any]) -> None:
        now = self.clock()
        with self._tx() as db:
            db.execute("INSERT INTO workers (worker, info, joined_at, last_seen, alive) VALUES (?, ?, ?, ?, 1)"
                       " ON CONFLICT(worker) DO UPDATE SET info=excluded.info, last_seen=excluded.last_seen, alive=1",
                       (worker_id, json.dumps(info, sort_keys=True), now, now))

    def _touch(self, db, worker_id: str, now: float) -> None:
        db.execute("UPDATE workers SET last_seen=?, alive=1 WHERE worker=?", (now, worker_id))

    # -- queries -----------------------------------------------------------------------------
    _JOB_ROW = ("key", "id", "stage", "state", "attempt", "worker", "progress", "message", "error", "started_at",
                "finished_at", "deps", "cpu", "gpu")

    def jobs(self, key: str | None = None) -> list[dict[str, Any]]:
        """Rows of every job in topological order (or of job ``key``), as dicts."""
        where, args = (" WHERE key=?", (key,)) if key is not None else ("", ())
        cols = ", ".join("last_error" if c == "error" else c for c in self._JOB_ROW)
        with self._lock:
            rows = self._db.execute(f"SELECT {cols} FROM jobs{where} ORDER BY seq", args).fetchall()
        return [{**dict(zip(self._JOB_ROW, row)), "deps": json.loads(row[-3])} for row in rows]

    def job(self, key: str) -> dict[str, Any] | None:
        return next(iter(self.jobs(key)), None)

    def spec(self, key: str) -> dict[str, Any] | None:
        """The job dict as planned (what its worker was handed)."""
        with self._lock:
            row = self._db.execute("SELECT spec FROM jobs WHERE key=?", (key,)).fetchone()
        return json.loads(row[0]) if row else None

    def attempts(self, key: str | None = None) -> list[dict[str, Any]]:
        names = ("key", "attempt", "worker", "started_at", "ended_at", "outcome", "error")
        where, args = (" WHERE key=?", (key,)) if key is not None else ("", ())
        with self._lock:
            rows = self._db.execute(f"SELECT {', '.join(names)} FROM attempts{where} ORDER BY started_at", args).fetchall()
        return [dict(zip(names, r)) for r in rows]

    def finished(self) -> bool:
        """No job is pending or running."""
        with self._lock:
            (n,) = self._db.execute("SELECT COUNT(*) FROM jobs WHERE state IN ('pending', 'running')").fetchone()
        return n == 0

    def status(self) -> dict[str, Any]:
        """Workers, queue depth, counts by state, throughput: what ``hwm status`` prints."""
        now = self.clock()
        with self._lock:
            db = self._db
            counts = {s: n for s, n in db.execute("SELECT state, COUNT(*) FROM jobs GROUP BY state")}
            blocking = self._blocking_keys(db)
            ready = 0
            for (deps,) in db.execute("SELECT deps FROM jobs WHERE state='pending'"):
                ready += not any(d in blocking for d in json.loads(deps))
            running = db.execute("SELECT worker, id, progress, message FROM jobs WHERE state='running'").fetchall()
            workers = []
            for wid, info, seen, alive in db.execute("SELECT worker, info, last_seen, alive FROM workers ORDER BY joined_at"):
                info = json.loads(info)
                workers.append({"worker": wid, "host": info.get("host"), "slots": info.get("slots"),
                                "resources": info.get("resources"), "alive": bool(alive), "last_seen_s": round(now - seen, 3),
                                "jobs": [{"id": j, "progress": p, "message": m} for w, j, p, m in running if w == wid]})
            first, last, n_done = db.execute("SELECT MIN(started_at), MAX(finished_at), COUNT(*) FROM jobs"
                                             " WHERE state='done' AND started_at IS NOT NULL").fetchone()
            failed = [{"id": i, "stage": s, "error": e}
                      for i, s, e in db.execute("SELECT id, stage, last_error FROM jobs WHERE state='failed' ORDER BY seq")]
        span = (last - first) if first is not None and last is not None else 0.0
        return {"jobs": sum(counts.values()), "ready": ready, "failed_jobs": failed, "workers": workers,
                **{state: counts.get(state, 0) for state in ("pending", "running", "done", "failed")},
                "throughput_jobs_per_min": round(60.0 * n_done / span, 3) if span > 0 else None}
