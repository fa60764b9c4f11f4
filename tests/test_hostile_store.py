"""Hostile peers, round two (issue 26): the store and the code a worker trusts. A planted artifact never returns, verify recomputes every key, code roots others can write are refused, the scheduler database is the owner's only, a standalone coordinator holds the store lock."""
from __future__ import annotations

import json

import pytest

from storage.store import Store
from workers import protocol as P
from workers.scheduler import Scheduler

from tests.test_hostile import _coord


@pytest.mark.timeout(60)
def test_a_worker_refuses_a_store_it_does_not_own_and_never_returns_a_planted_artifact(tmp_path, monkeypatch):
    """Class 4: the default store in the shared temp dir, made first by another user (or left
    open to others, or a link), is refused with one line; an artifact already in the worker's
    store under the job's key is not uploaded as its result, nor used as an input unless its files
    are the coordinator's."""
    import os
    import tempfile

    from storage.errors import StoreError
    from storage.store import owned_dir
    from tests.test_workers import _one_artifact, make_job
    from workers.worker import Worker

    monkeypatch.setattr(tempfile, "gettempdir", lambda: str(tmp_path))
    default = tmp_path / f"hwm-worker-{os.getuid()}"
    default.mkdir(mode=0o755)
    os.chmod(default, 0o755)
    with pytest.raises(StoreError, match="other users can reach it; chmod 700"):
        Worker("inprocess", transport=object())
    os.chmod(default, 0o700)
    real_uid = os.getuid()
    monkeypatch.setattr(os, "getuid", lambda: real_uid + 1)  # as if another user had made it
    with pytest.raises(StoreError, match="belongs to uid .* another user may have planted it"):
        owned_dir(default)
    monkeypatch.undo()
    (tmp_path / "link").symlink_to(default)
    with pytest.raises(StoreError, match="link or not a directory"):
        owned_dir(tmp_path / "link")
    fresh = owned_dir(tmp_path / "fresh")
    assert fresh.stat().st_mode & 0o777 == 0o700

    # a planted artifact under the job's key (its manifest matches the job, its file does not)
    coord = _coord(tmp_path)
    up_job = make_job("up", {"x": 2, "payload_kb": 1})
    _one_artifact(coord.store, up_job, payload_kb=1)
    job = make_job("j", {"x": 1}, upstream=[up_job])
    coord.scheduler.add_jobs([job])
    mine = Store(owned_dir(tmp_path / "mine"))
    for key, spec in ((job["key"], job), (up_job["key"], up_job)):
        tmp = mine.new_tmp()
        (tmp / "out.json").write_text(json.dumps({"x": 666, "total": 666, "acc": 0}))
        mine.commit(key, tmp, {f: spec[f] for f in ("id", "stage", "params", "inputs", "code_digest", "seed")})
    w = Worker("inprocess", store=mine, isolation="inprocess", code_digest="same", log=lambda m: None,
               transport=P.LocalTransport(coord.handlers(), coord.token))
    w.run(max_idle_s=0.5)
    assert coord.scheduler.job(job["key"])["state"] == "done", [a["error"] for a in coord.scheduler.attempts(job["key"])]
    got = json.loads((coord.store.artifact_dir(job["key"]) / "out.json").read_text())
    assert got["total"] == 1 + 2  # computed here from the coordinator's input, not the planted 666


@pytest.mark.timeout(60)
def test_verify_recomputes_each_key_from_its_manifest(tmp_path, capsys):
    """Class 8: an artifact directory swapped for another key's artifact, or a manifest whose
    params were edited together with its file, fails `hwm verify` and is quarantined."""
    import shutil

    from storage.store import sha256_file
    from tests.test_workers import _one_artifact, make_job
    from workers.cli import main

    store = Store(tmp_path / "s")
    ka, kb, kc = (_one_artifact(store, make_job(n, {"x": i, "payload_kb": 1})) for i, n in enumerate("abc"))
    assert main(["verify", "--store", str(store.root)]) == 0  # honest artifacts pass
    # swap: a's directory now holds b's artifact (files, hashes and manifest all consistent)
    shutil.rmtree(store.artifact_dir(ka))
    shutil.copytree(store.artifact_dir(kb), store.artifact_dir(ka))
    # edit: c's params and out.json changed together, sha256 and size updated (and the key field kept)
    d = store.artifact_dir(kc)
    (d / "out.json").write_text(json.dumps({"x": 99, "total": 99, "acc": 0}))
    man = json.loads((d / "manifest.json").read_text())
    man["params"]["x"] = 99
    man["files"]["out.json"] = {"sha256": sha256_file(d / "out.json"), "size": (d / "out.json").stat().st_size}
    (d / "manifest.json").write_text(json.dumps(man))
    capsys.readouterr()
    assert main(["verify", "--store", str(store.root)]) == 1
    err = capsys.readouterr().err
    assert "moved or swapped" in err and "give key" in err
    assert sorted(store.keys()) == [kb]
    assert len(list((store.root / "quarantine").iterdir())) == 2


@pytest.mark.timeout(60)
def test_code_roots_others_can_write_are_refused_and_missing_ones_never_imported(tmp_path):
    """Class 9: a job whose code root another user can write fails with one line (once: a retry
    would be refused again); a root that does not exist here is not put on the import path."""
    import os

    from tests.test_workers import REPO, make_job
    from workers.codedigest import UnsafeCodeRoot, safe_code_roots
    from workers.worker import Worker

    notes = []
    assert safe_code_roots([str(tmp_path / "nowhere"), "relative/dir", str(REPO)], notes.append) == [REPO]
    assert len(notes) == 2 and all("does not exist on this host" in n for n in notes)
    shared = tmp_path / "shared"
    (shared / "inner").mkdir(parents=True)
    os.chmod(shared, 0o777)  # a world-writable directory above the root, without the sticky bit
    for root in (shared, shared / "inner"):
        with pytest.raises(UnsafeCodeRoot, match="writable by other users.*chmod go-w"):
            safe_code_roots([str(root)])
    os.chmod(shared, 0o1777)  # sticky (like /tmp): others cannot replace inner
    assert safe_code_roots([str(shared / "inner")]) == [shared / "inner"]

    coord = _coord(tmp_path)
    job = {**make_job("j", {"x": 1}), "code_roots": [str(shared), str(REPO)]}
    coord.scheduler.add_jobs([job])
    w = Worker("inprocess", store=Store(tmp_path / "w"), isolation="inprocess", code_digest="same",
               log=lambda m: None, transport=P.LocalTransport(coord.handlers(), coord.token))
    w.run(max_idle_s=0.5)
    rec = coord.scheduler.job(job["key"])
    assert rec["state"] == "failed" and rec["attempt"] == 1
    assert "writable by other users" in rec["error"] and "\n" not in rec["error"]


@pytest.mark.timeout(60)
def test_the_scheduler_database_and_its_wal_are_the_owners_only(tmp_path):
    """Class 10: scheduler.sqlite, -wal and -shm (jobs' params, workers' hosts) are mode 0600."""
    import os

    from tests.test_workers import make_job

    store = Store(tmp_path / "s")
    old = os.umask(0o022)
    try:
        sched = Scheduler.for_store(store)
        sched.add_jobs([make_job("j", {"x": 1})])
        db = store.state_dir() / "scheduler.sqlite"
        files = [db, db.with_name(db.name + "-wal"), db.with_name(db.name + "-shm")]
        assert all(f.exists() for f in files)
        assert [f.stat().st_mode & 0o777 for f in files] == [0o600] * 3
        assert store.state_dir().stat().st_mode & 0o077 == 0
        sched.close()
    finally:
        os.umask(old)


@pytest.mark.timeout(90)
def test_a_standalone_coordinator_holds_the_store_lock(tmp_path):
    """Class 10: `python -m workers.coordinator` takes the locks `hwm run` takes: `hwm gc` and a
    second coordinator on the same store are refused while it runs."""
    import subprocess
    import sys

    from tests.test_workers import REPO, free_port, wait_for
    from workers.cli import main

    store = tmp_path / "s"
    cmd = [sys.executable, "-m", "workers.coordinator", "--store", str(store), "--port"]
    coord = subprocess.Popen([*cmd, str(free_port())], cwd=REPO, stderr=subprocess.PIPE)
    try:
        lock = store / "state" / "scheduler.lock"
        wait_for(lambda: lock.exists() and "workers.coordinator" in lock.read_text(), 30, "the coordinator's lock")
        assert main(["gc", "--store", str(store), "--yes"]) == 1
        second = subprocess.run([*cmd, str(free_port())], cwd=REPO, capture_output=True, text=True, timeout=60)
        assert second.returncode == 2 and "another hwm run (python -m workers.coordinator: pid" in second.stderr
        assert coord.poll() is None
    finally:
        coord.terminate()
        coord.wait(timeout=30)

