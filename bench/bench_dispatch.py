"""Dispatch benchmark of the zenoh executor -> reports/bench/dispatch.json.

1. Dispatch overhead per job: one worker (one slot) runs no-op toy jobs in-process; per job we
   take the interval between two acknowledged results minus the time spent executing the job
   (which includes the store's fsync'ed commit). That is the scheduler + zenoh cost of one job
   (complete + next claim in one query, SQLite transactions, worker loop). Target: median < 2 ms.
   Also reported: the end-to-end wall time per no-op job in the default subprocess isolation
   (a fresh interpreter per job), which is what a real job pays on top of its own work.
2. Scaling: the same CPU-bound jobs on 1 and on 2 workers (subprocess isolation); ratio of
   throughputs. Target >= 1.8x on 2 free cores (the machine may be shared: see "load").
3. Time from kill -9 of a worker to its job being re-queued (liveliness DELETE) and re-claimed.

Run: .venv/bin/python bench/bench_dispatch.py [--quick] [--jobs 200] [--cpu-jobs 8] [--spin 3000000]
(--quick: a few jobs of each kind, seconds; the figures are then only a smoke check)
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import socket
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from storage.store import Store  # noqa: E402
from tests.test_workers import free_port, make_job, matrix  # noqa: E402
from workers.coordinator import Coordinator  # noqa: E402
from workers.execute import spawn_worker, stop_workers  # noqa: E402
from workers.scheduler import Scheduler  # noqa: E402


def wait(cond, timeout, every=0.01, procs=(), logs=""):
    """Until ``cond()``; a worker of ``procs`` that exits stops the wait at once (its log says why)."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        if cond():
            return True
        dead = [p for p in procs if p.poll() is not None]
        if dead:
            raise RuntimeError(f"worker {dead[0].pid} exited with {dead[0].returncode}; see its log under {logs}")
        time.sleep(every)
    raise TimeoutError(f"benchmark step timed out ({timeout} s); worker logs are under {logs}")


def start_worker(coord, port: int, log: Path, extra=None):
    """A local worker of ``coord``: its code digest and its run token (without the token the
    coordinator refuses every request and the benchmark waited 600 s for nothing)."""
    return spawn_worker(port, extra=extra, log_file=open(log, "wb"), code_digest=coord.code_digest, token=coord.token)


def run_jobs(tmp: Path, jobs, n_workers: int, extra=None, lease_s=30.0, stats=False):
    store = Store(tmp / "store")
    sched = Scheduler.for_store(store, lease_s=lease_s)
    sched.add_jobs(jobs)
    port = free_port()
    coord = Coordinator(store, sched, f"tcp/127.0.0.1:{port}", log=lambda m: None).start()
    procs, files = [], []
    try:
        for i in range(n_workers):
            args = list(extra or [])
            if stats:
                files.append(tmp / f"stats{i}.json")
                args += ["--stats-file", str(files[-1])]
            procs.append(start_worker(coord, port, tmp / f"w{i}.log", args))
        # time from the first claim to the last completion: worker start-up is not dispatch
        wait(sched.finished, 600, every=0.005, procs=procs, logs=tmp)
        att = sched.attempts()
        span = max(a["ended_at"] for a in att) - min(a["started_at"] for a in att)
    finally:
        stop_workers(procs)
        coord.close()
        sched.close()
    per_job = [json.loads(f.read_text())["dispatch_s"] for f in files if f.exists()]
    return span, [x for xs in per_job for x in xs]


def kill9_requeue(tmp: Path, repeats: int = 3, sleep_s: float = 5.0):
    out = []
    for r in range(repeats):
        d = tmp / f"kill{r}"
        d.mkdir(parents=True)
        store = Store(d / "store")
        sched = Scheduler.for_store(store, lease_s=30.0)
        jobs = matrix(2, f"k{r}", sleep_s=sleep_s)
        sched.add_jobs(jobs)
        port = free_port()
        coord = Coordinator(store, sched, f"tcp/127.0.0.1:{port}", log=lambda m: None).start()
        procs = []
        try:
            procs.append(start_worker(coord, port, d / "w0.log"))
            wait(lambda: any(j["state"] == "running" for j in sched.jobs()), 60, procs=procs, logs=d)
            victim = next(j for j in sched.jobs() if j["state"] == "running")
            procs.append(start_worker(coord, port, d / "w1.log"))
            wait(lambda: sum(w["alive"] for w in sched.status()["workers"]) == 2, 60, procs=procs, logs=d)
            wait(lambda: sum(j["state"] == "running" for j in sched.jobs()) == 2, 60, procs=procs, logs=d)  # both busy
            t0 = time.time()
            os.kill(procs[0].pid, signal.SIGKILL)
            wait(lambda: victim["worker"] in coord.lost_at, 30, every=0.001)
            requeued = coord.lost_at[victim["worker"]] - t0
            out.append({"requeue_ms": round(requeued * 1000, 1)})
        finally:
            stop_workers(procs)
            coord.close()
            sched.close()
    return out


def raw_scaling(spin: int, jobs: int) -> dict:
    """The same CPU work in bare processes (no hwm): what this machine's cores allow right now."""
    import subprocess

    code = f"acc=0\nfor i in range({spin}): acc=(acc*31+i)%1000003"
    out = {}
    for n in (1, 2):
        t0 = time.perf_counter()
        todo = jobs
        while todo > 0:
            ps = [subprocess.Popen([sys.executable, "-c", code]) for _ in range(min(n, todo))]
            for p in ps:
                p.wait()
            todo -= len(ps)
        out[f"{n}_procs_s"] = round(time.perf_counter() - t0, 3)
    out["ratio"] = round(out["1_procs_s"] / out["2_procs_s"], 3)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=200, help="no-op jobs for the dispatch overhead")
    ap.add_argument("--subprocess-jobs", type=int, default=20, help="no-op jobs with subprocess isolation")
    ap.add_argument("--cpu-jobs", type=int, default=8, help="CPU-bound jobs for the scaling run")
    ap.add_argument("--spin", type=int, default=15_000_000, help="loop iterations per CPU-bound job")
    ap.add_argument("--quick", action="store_true", help="a few jobs of each kind (seconds): a smoke check")
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "bench" / "dispatch.json")
    args = ap.parse_args()
    if args.quick:
        args.jobs, args.subprocess_jobs, args.cpu_jobs, args.spin = 20, 2, 2, 200_000
    tmp = Path(tempfile.mkdtemp(prefix="hwm-bench-"))
    res: dict = {"host": socket.gethostname(), "cpus": os.cpu_count(), "python": platform.python_version(),
                 "load_before": os.getloadavg(), "quick": args.quick}

    # 1. dispatch overhead, no-op jobs run inside the worker
    jobs = matrix(args.jobs, "noop")
    span, per_job = run_jobs(tmp / "noop", jobs, 1, extra=["--isolation", "inprocess"], stats=True)
    per_job.sort()
    res["dispatch"] = {
        "jobs": args.jobs, "median_ms": round(1000 * statistics.median(per_job), 3),
        "p90_ms": round(1000 * per_job[int(0.9 * len(per_job))], 3),
        "wall_per_job_ms": round(1000 * span / args.jobs, 3), "target_ms": 2.0,
        "definition": "one worker, one slot: interval between two acknowledged results minus the job's "
                      "in-process execute_job time (incl. the store's fsync'ed commit)",
    }
    print("dispatch", res["dispatch"], flush=True)
    span, _ = run_jobs(tmp / "noop-sub", matrix(args.subprocess_jobs, "noopsub"), 1)
    res["subprocess_noop_wall_per_job_ms"] = round(1000 * span / args.subprocess_jobs, 1)
    print("subprocess no-op per job ms", res["subprocess_noop_wall_per_job_ms"], flush=True)

    # 2. throughput 1 vs 2 workers on CPU-bound jobs (subprocess isolation, as in real runs);
    #    the same work in bare processes says what the (possibly shared) cores allow
    scaling = {}
    for n in (1, 2):
        cpu_jobs = [make_job(f"cpu{n}[x={i}]", {"x": i, "spin": args.spin}) for i in range(args.cpu_jobs)]
        span, _ = run_jobs(tmp / f"cpu{n}", cpu_jobs, n)
        scaling[f"{n}_workers"] = {"wall_s": round(span, 3), "jobs_per_s": round(args.cpu_jobs / span, 3)}
        print(n, "workers", scaling[f"{n}_workers"], flush=True)
    scaling["ratio"] = round(scaling["2_workers"]["jobs_per_s"] / scaling["1_workers"]["jobs_per_s"], 3)
    scaling["target_ratio"] = 1.8
    scaling["jobs"], scaling["spin"] = args.cpu_jobs, args.spin
    res["scaling"] = scaling
    res["raw_scaling_same_work"] = raw_scaling(args.spin, args.cpu_jobs)
    print("raw", res["raw_scaling_same_work"], flush=True)

    # 3. kill -9 -> re-queue
    res["kill9"] = kill9_requeue(tmp, *((1, 2.0) if args.quick else ()))
    print("kill9", res["kill9"], flush=True)
    res["load_after"] = os.getloadavg()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {args.out}")
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
