"""``hwm report``: rebuild the published stages from whatever results are stored, computing nothing else.

It builds every stage that declares ``publish`` or ``partial_inputs`` (or the one ``--stage``
names). A stage that declares ``partial_inputs: true`` may be built while some of its inputs
are missing: its inputs are cut down to the artifacts present and it is told what was planned
(``workers.pipeline.EXPECTED_INPUTS``), so it can list the missing ones instead of failing. A
complete, cached artifact is just copied out again.
"""
from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

from storage.errors import CorruptArtifactError
from storage.store import Store
from workers.pipeline import EXPECTED_INPUTS, Pipeline, content_key, params_fields
from workers.runner import execute_job


def build_report_from_store(pipeline: Pipeline, store: Store, stage: str | None = None,
                            publish_dir: Path | None = None) -> int:
    names = [stage] if stage else [n for n, s in pipeline.stages.items() if s.publish or s.partial_inputs]
    if not names or stage and stage not in pipeline.stages:
        print(f"error: {pipeline.path}: " + (f"no stage {stage!r}" if stage else "no stage declares publish: or "
              "partial_inputs:") + f"; pass --stage NAME (stages: {', '.join(pipeline.stages)})", file=sys.stderr)
        return 2
    return max([_build(pipeline, store, name, publish_dir, named=bool(stage)) for name in names])


def _build(pipeline: Pipeline, store: Store, name: str, publish_dir: Path | None, named: bool = False) -> int:
    spec = pipeline.stages[name]
    jobs = [j for j in pipeline.jobs() if j.stage == name]
    if len(jobs) != 1:
        print(f"error: stage {name!r} has {len(jobs)} jobs (a matrix); hwm report builds single-job stages",
              file=sys.stderr)
        return 2
    job = jobs[0].to_dict()
    present = {s: [k for k in keys if store.has(k)] for s, keys in job["inputs"].items()}
    missing = sum(len(keys) - len(present[s]) for s, keys in job["inputs"].items())
    if missing and not spec.partial_inputs:
        print(f"error: stage {name!r}: {missing} upstream artifacts are not in the store; run `hwm run` first "
              "(or declare partial_inputs: true in pipeline.yaml to build it from what is stored)", file=sys.stderr)
        return 1
    if missing and not any(ks for s, ks in present.items() if not s.startswith("@")):
        # e.g. `make report` after `make all FAMILY=maze`: the other family has nothing to build from
        print(f"{'error: ' if named else ''}stage {name!r}: none of its {missing} upstream artifacts is stored yet; "
              f"not built (`hwm run --only {name}` computes them)", file=sys.stderr)
        return 1 if named else 0
    if missing:
        if EXPECTED_INPUTS in params_fields(spec.params_cls):  # the stage's Params asks to be told what was planned
            upstream = {j.key: j for j in pipeline.jobs()}
            job["params"][EXPECTED_INPUTS] = {s: [upstream[k].matrix for k in keys if k in upstream]
                                              for s, keys in job["inputs"].items() if not s.startswith("@")}
        job["inputs"] = {s: ks for s, ks in present.items() if ks}
        job["deps"] = [k for ks in job["inputs"].values() for k in ks]
        job["partial_of"] = job["key"]  # recorded in the manifest: its key can be recomputed
        job["key"] = content_key({"partial_of": job["key"], "inputs": job["inputs"]})
        job["id"] += "[partial]"
        print(f"{missing} upstream artifacts are not in the store yet; building a partial {name}", file=sys.stderr)
    execute_job(job, store, threads=1, device="cpu", check=False)  # a partial job's key is ours
    try:  # a cached artifact is copied out only after its hashes check out (issue 14, case 6)
        store.verify(job["key"])
    except CorruptArtifactError as e:  # verify quarantined it: build it again
        print(f"{e}; rebuilding it", file=sys.stderr)
        execute_job(job, store, threads=1, device="cpu", check=False)
    out_dir = publish_path(spec.publish or "reports", publish_dir)
    publish(store, job["key"], out_dir)
    print(f"{name} {job['key'][:12]} -> {out_dir}/", file=sys.stderr)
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


def publish_path(publish: str, publish_dir: Path | None) -> Path:
    """Where a stage's ``publish:`` directory goes: ``--publish-dir D`` takes the place of its first
    component, so stages publishing to ``reports`` and ``reports/pusht`` land in D and D/pusht
    instead of overwriting each other in D."""
    parts = Path(publish).parts
    return Path(publish) if publish_dir is None else Path(publish_dir).joinpath(*parts[1:])


def publish_finished(pipeline: Pipeline, store: Store, publish_dir: Path | None = None) -> list[str]:
    """After a run: every stage that declares ``publish`` and has a single finished job is copied
    out. Returns one line per copy."""
    lines = []
    for name, spec in pipeline.stages.items():
        jobs = [j for j in pipeline.jobs() if j.stage == name]
        if spec.publish and len(jobs) == 1 and store.has(jobs[0].key):
            dst = publish_path(spec.publish, publish_dir)
            publish(store, jobs[0].key, dst)
            lines.append(f"{name} {jobs[0].key[:12]} -> {dst}/")
    return lines
