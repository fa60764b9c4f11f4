"""A worker's jobs: one claimed job (``RunningJob``) and the child process that runs it.

``python -m workers.worker_main --exec JOB.json`` is the child: it dies with its worker (PDEATHSIG),
then runs the job through ``workers.runner``, speaking its line protocol on stdout.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any, Callable

from storage.store import Store
from workers.codedigest import REPO_ROOT, safe_code_roots
from workers.runner import main as run_job
from workers.jobdb import job_resources


class RunningJob:
    """One claimed job and the thread that fetches, runs and uploads it."""

    def __init__(self, job: dict[str, Any]):
        self.job = job
        self.key, self.attempt = job["key"], int(job["attempt"])
        self.progress, self.message = 0.0, "starting"
        self.proc: subprocess.Popen | None = None
        self.outcome: tuple[str, str] | None = None  # ("done", "") | ("failed", error)
        self.cancelled = False
        self.timed_out = False  # killed by the job's timeout_s watchdog
        self.final = False  # failed in a way a retry would repeat (the stage raised, or timed out)
        self.finished = threading.Event()  # set by the slot thread when fetch/run/upload ended
        self.exec_s = 0.0
        self.cpu, self.gpu = job_resources(job)

    def cancel(self, timed_out: bool = False) -> None:
        """Kill the job's process: no longer ours (cancelled), or past its ``timeout_s``."""
        self.timed_out, self.cancelled = self.timed_out or timed_out, self.cancelled or not timed_out
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()


def run_child(rj: RunningJob, store: Store, device_opt: str, log: Callable[[str], None]) -> tuple[int, str]:
    """Run ``rj`` in a child process (``--exec``): a crash loses only that job; progress lines are
    followed, its ``timeout_s`` enforced; (exit code, one-line error)."""
    threads = rj.cpu
    tmp = Path(store.new_tmp())
    job_file = tmp / "job.json"
    job_file.write_text(json.dumps(rj.job))
    err_file = tmp / "stderr.log"
    # the coordinator's code roots where they exist here (same checkout path) and others cannot
    # write them (else UnsafeCodeRoot: the job fails), else ours
    roots = [str(r) for r in safe_code_roots(rj.job.get("code_roots", []), log)] or [str(REPO_ROOT)]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads), PYTHONUNBUFFERED="1",
               PYTHONPATH=os.pathsep.join([*roots, str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]))
    device = ("cuda" if rj.gpu else "cpu") if device_opt == "auto" else device_opt
    cmd = [sys.executable, "-m", "workers.worker_main", "--exec", str(job_file), "--store", str(store.root),
           "--threads", str(threads), "--device", device]
    try:
        with open(err_file, "wb") as ef:
            rj.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=ef, stdin=subprocess.DEVNULL,
                                       cwd=REPO_ROOT, env=env)
            if rj.cancelled:
                rj.proc.kill()
            limit = float(rj.job.get("timeout_s") or 0)
            watchdog = threading.Timer(limit, rj.cancel, kwargs={"timed_out": True})
            watchdog.daemon = True
            if limit > 0:
                watchdog.start()
            for line in rj.proc.stdout:
                kind, _, rest = line.decode(errors="replace").partition(" ")
                if kind == "PROGRESS":
                    try:
                        msg = json.loads(rest)
                        rj.progress, rj.message = float(msg["fraction"]), str(msg.get("message", ""))
                    except (ValueError, KeyError):
                        pass
            rc = rj.proc.wait()
            watchdog.cancel()
        if rj.timed_out:
            return 1, (f"timed out after {limit:.0f} s and killed; raise 'timeout:' of stage {rj.job.get('stage')!r} "
                       "in pipeline.yaml (or hwm run --timeout), or find why it hangs")
        if rc <= 0:
            return rc, f"job process killed by signal {-rc}" if rc else ""
        lines = [ln for ln in err_file.read_text(errors="replace").splitlines() if ln.strip()]
        errs = [ln for ln in lines if ln.startswith("ERROR ")]
        return rc, (errs[-1][6:] if errs else (lines[-1] if lines else f"exit code {rc}"))[:500]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _exec_child(argv: list[str]) -> int:
    """Child side: die with the worker (PDEATHSIG), then run the job via ``workers.runner``."""
    import ctypes

    parent = os.getppid()
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the worker died before prctl took effect
        return 1
    return run_job(argv)
