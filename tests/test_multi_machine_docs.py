"""docs/multi-machine.md shows the Slurm script that is in the repo, and a worker started by it
runs the jobs and leaves when the run ends."""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from storage.store import Store
from workers import protocol as P
from workers.coordinator import Coordinator
from workers.scheduler import Scheduler

from tests.test_workers import done_once, free_port, matrix, wait_for

REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / "scripts" / "slurm-workers.sbatch"


def test_the_docs_show_the_script_verbatim():
    doc = (REPO / "docs" / "multi-machine.md").read_text()
    m = re.search(r"<!-- slurm-workers.sbatch: begin -->\n```bash\n(.*?)```\n<!-- slurm-workers.sbatch: end -->", doc, re.S)
    assert m, "docs/multi-machine.md lost its slurm-workers.sbatch markers"
    assert m.group(1) == SCRIPT.read_text()
    assert "--token-file" in m.group(1) and "--exit-when-idle" in m.group(1)


@pytest.mark.timeout(120)
def test_a_worker_started_by_the_script_runs_the_jobs_and_leaves_when_the_run_ends(tmp_path):
    store = Store(tmp_path / "store")
    sched = Scheduler.for_store(store, lease_s=5.0)
    jobs = matrix(2, "slurm")
    sched.add_jobs(jobs)
    port = free_port()
    coord = Coordinator(store, sched, f"tcp/127.0.0.1:{port}", log=lambda m: None).start()
    env = {**os.environ, "SLURM_SUBMIT_DIR": str(REPO), "SLURM_CPUS_PER_TASK": "1", "HWM_IDLE_S": "2",
           "HWM": f"{sys.executable} -m workers.cli", "TMPDIR": str(tmp_path), "PYTHONPATH": str(REPO)}
    log = open(tmp_path / "worker.log", "wb")
    proc = subprocess.Popen(["bash", str(SCRIPT), f"127.0.0.1:{port}", str(store.state_dir() / P.TOKEN_FILE)],
                            env=env, stdout=log, stderr=log)
    try:
        wait_for(sched.finished, 60, "the script's worker to run the jobs", every=0.1)
        done_once(sched, [j["key"] for j in jobs])
    finally:
        coord.close()  # the run ends
        sched.close()
    try:
        assert proc.wait(timeout=60) == 0, (tmp_path / "worker.log").read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
