"""``hwm report``: rebuild the report from whatever results are stored, computing nothing else.

The report job normally depends on every sweep point. Here its inputs are cut down to the
artifacts present in the store; the stage lists the missing points instead of failing. A
complete, cached report is just copied out again.
"""
from __future__ import annotations

import hashlib
import json
import shutil
import sys
from pathlib import Path

from storage.errors import CorruptArtifactError
from storage.store import Store
from workers.pipeline import Pipeline, canonical_json
from workers.runner import execute_job


def build_report_from_store(pipeline: Pipeline, store: Store, stage: str = "report",
                            publish_dir: Path | None = None) -> int:
    jobs = [j for j in pipeline.jobs() if j.stage == stage]
    if not jobs:
        print(f"error: {pipeline.path}: no stage {stage!r}; pass --stage NAME", file=sys.stderr)
        return 2
    job = jobs[0].to_dict()
    present = {s: [k for k in keys if store.has(k)] for s, keys in job["inputs"].items()}
    missing = sum(len(keys) - len(present[s]) for s, keys in job["inputs"].items())
    if missing:
        # a stage with an `expected_points` param is told every planned upstream matrix point, so it
        # can list the missing ones
        if "expected_points" in job["params"] and not job["params"]["expected_points"]:
            upstream = {j.key: j for j in pipeline.jobs()}
            job["params"]["expected_points"] = [upstream[k].matrix for keys in job["inputs"].values()
                                                for k in keys if k in upstream and upstream[k].matrix]
        job["inputs"] = {s: ks for s, ks in present.items() if ks}
        job["deps"] = [k for ks in job["inputs"].values() for k in ks]
        job["key"] = hashlib.sha256(canonical_json({"partial_of": job["key"], "inputs": job["inputs"]}).encode()).hexdigest()
        job["id"] += "[partial]"
        print(f"{missing} upstream artifacts are not in the store yet; building a partial report", file=sys.stderr)
    manifest = execute_job(job, store, threads=1, device="cpu", check=False)  # a partial job's key is ours
    try:  # a cached report is copied out only after its hashes check out (issue 14, case 6)
        store.verify(job["key"])
    except CorruptArtifactError as e:  # verify quarantined it: build it again
        print(f"{e}; rebuilding it", file=sys.stderr)
        manifest = execute_job(job, store, threads=1, device="cpu", check=False)
    spec = pipeline.stages[stage]
    out_dir = Path(publish_dir or spec.publish or "reports")
    publish(store, job["key"], out_dir)
    print(f"report {job['key'][:12]} -> {out_dir}/", file=sys.stderr)
    return 0


def publish(store: Store, key: str, dst: Path) -> None:
    """Copy a finished artifact's top-level files to ``dst`` for reading, after verifying their
    hashes; files that the previous copy listed (its ``summary.json`` "files") and this one
    lacks are removed, anything else in ``dst`` (e.g. reports/bench) is kept."""
    manifest = store.verify(key)
    dst.mkdir(parents=True, exist_ok=True)
    try:
        old = json.loads((dst / "summary.json").read_text()).get("files", [])
    except (OSError, ValueError, AttributeError):
        old = []
    for name in old if isinstance(old, list) else []:
        if isinstance(name, str) and "/" not in name and name not in manifest["files"]:
            (dst / name).unlink(missing_ok=True)
    src = store.artifact_dir(key)
    for name in manifest["files"]:
        if "/" not in name:
            shutil.copyfile(src / name, dst / name)


def publish_finished(pipeline: Pipeline, store: Store, publish_dir: Path | None = None) -> list[str]:
    """After a run: every stage that declares ``publish`` and has a single finished job is copied
    out. Returns one line per copy."""
    lines = []
    for name, spec in pipeline.stages.items():
        jobs = [j for j in pipeline.jobs() if j.stage == name]
        if spec.publish and len(jobs) == 1 and store.has(jobs[0].key):
            dst = Path(publish_dir or spec.publish)
            publish(store, jobs[0].key, dst)
            lines.append(f"{name} {jobs[0].key[:12]} -> {dst}/")
    return lines
