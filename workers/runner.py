"""Run one job in this process: verified inputs in, atomically committed artifact out.

The same function runs under the local executor and inside a zenoh worker (which first
fetches the inputs into its own store). As a program it speaks a line protocol on stdout, so a
parent process can follow it without sharing memory or unpickling anything:

    PROGRESS {"fraction": 0.4, "message": "epoch 2/5"}
    RESULT {"key": ..., "duration_s": ..., ...manifest...}

Exit codes: 0 done, 1 the stage raised, 3 an input artifact was corrupt (quarantined; the
scheduler must recompute it), 2 bad invocation.
"""
from __future__ import annotations

import argparse
import errno
import json
import logging
import os
import platform
import socket
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable

from stages.api import InputArtifact, JobContext
from stages.host import cpu_name
from storage.errors import CorruptArtifactError
from storage.store import Store
from workers.codedigest import REPO_ROOT, code_digest, safe_code_roots
from workers.pipeline import import_entry, job_key, job_seed, manifest_key_problem

EXIT_STAGE_FAILED = 1
EXIT_CORRUPT_INPUT = 3


class MissingOutputError(RuntimeError):
    pass


log = logging.getLogger("hwm.runner")


class StaleJobError(RuntimeError):
    """A job spec whose key does not follow from its content and this checkout's code."""


def check_job(job: dict[str, Any]) -> None:
    """Recompute the job's code digest (from the code this process will import) and its key (from
    the spec): a spec planned with other code, or edited after planning, must not run under its
    key (issue 14, case 5)."""
    roots = tuple(dict.fromkeys([*safe_code_roots(job.get("code_roots", []), log.info), REPO_ROOT]))
    module = str(job["entry"]).split(":")[0]
    ours = code_digest(roots, module)
    if ours != job["code_digest"]:
        raise StaleJobError(f"job {job.get('id')} was planned with code {str(job['code_digest'])[:12]} but {module} "
                            f"here is {ours[:12]} (edited since, or another checkout); rerun `hwm run` to re-plan")
    key = job_key(job["stage"], job["entry"], ours, job["params"], job["inputs"], int(job.get("pipeline_seed", 0)))
    if key != job["key"] or job_seed(key) != job["seed"]:
        raise StaleJobError(f"job {job.get('id')}: its key {str(job['key'])[:12]} does not follow from its spec "
                            f"({key[:12]}); the spec was altered after planning; rerun `hwm run` to re-plan")


def load_inputs(job: dict[str, Any], store: Store) -> tuple[dict[str, list[InputArtifact]], dict[str, Path]]:
    """Hash-verify every input (raises CorruptArtifactError) and describe it for the stage."""
    inputs: dict[str, list[InputArtifact]] = {}
    files: dict[str, Path] = {}
    for stage, keys in job["inputs"].items():
        arts = []
        for key in keys:
            if not store.has(key):
                raise CorruptArtifactError(f"input {stage}/{key[:12]} is missing or truncated in {store.root}; it will be recomputed")
            man = store.verify(key, manifest_key_problem)
            arts.append(InputArtifact(stage=stage, key=key, path=store.artifact_dir(key),
                                      params=man.get("params", {}), summary=man.get("summary") or {}))
        if stage.startswith("@"):  # a file-valued param: one artifact holding one file
            (only,) = [n for n in store.manifest(keys[0])["files"]]
            files[stage[1:]] = store.artifact_dir(keys[0]) / only
        else:
            inputs[stage] = arts
    return inputs, files


def execute_job(job: dict[str, Any], store: Store, progress: Callable[..., None] | None = None,
                threads: int = 1, device: str = "auto", check: bool = True) -> dict[str, Any]:
    """Run ``job`` (a ``Job.to_dict()``) and commit its artifact; return the manifest. ``check``:
    recompute its key first (off only for jobs this process derived itself, e.g. a partial report)."""
    key = job["key"]
    if store.has(key):  # someone finished it meanwhile: exactly one artifact per key
        return store.manifest(key)
    if check:
        check_job(job)
    inputs, files = load_inputs(job, store)
    module, run = import_entry(job["entry"], job.get("code_roots", []))
    params = module.Params(**{**job["params"], **{name: str(path) for name, path in files.items()}})  # local copies
    out = store.new_tmp()
    ctx = JobContext(key=key, stage=job["stage"], seed=job["seed"], out=out, scratch=store.scratch_dir(key),
                     inputs=inputs, threads=threads, device=device, files=files,
                     progress=progress or (lambda *a, **k: None),
                     log=logging.getLogger(f"hwm.stage.{job['stage']}"))
    start = time.time()
    summary = run(params, ctx)
    duration = time.time() - start
    missing = [name for name in job.get("outs", []) if not (out / name).exists()]
    if missing:
        raise MissingOutputError(f"stage {job['stage']!r} did not write its declared outs {missing}; "
                                 f"fix {job['entry']} or the outs list in pipeline.yaml")
    manifest = {
        "id": job["id"], "stage": job["stage"], "entry": job["entry"], "params": job["params"],
        "matrix": job.get("matrix", {}), "seed": job["seed"], "code_digest": job["code_digest"],
        # what the key is computed from, so that `hwm verify` can recompute it (manifest_key_problem)
        **({"partial_of": job["partial_of"]} if "partial_of" in job else {"pipeline_seed": int(job.get("pipeline_seed", 0))}),
        "inputs": job["inputs"], "summary": summary or {}, "duration_s": round(duration, 3),
        "created_by": socket.gethostname(), "cpu": f"{cpu_name()} ({os.cpu_count()} cores)", "threads": threads,
        "device": device, "python": platform.python_version(),
    }
    try:
        store.commit(key, out, manifest)
    except CorruptArtifactError as e:  # the stage's own output is broken: a stage bug, not an input problem
        raise MissingOutputError(f"stage {job['stage']!r} wrote an invalid output: {e}") from None
    store.remove_scratch(key)
    return store.manifest(key)


def disk_message(e: OSError, store_root: Path) -> str:
    """One line for an OSError; a full disk names the store and the fix."""
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        return (f"the disk holding {store_root} is full ({e.strerror}); free space (e.g. `hwm gc`) and rerun: "
                "finished jobs are kept")
    return f"{type(e).__name__}: {e}"


def _emit(kind: str, obj: dict[str, Any]) -> None:
    sys.stdout.write(f"{kind} {json.dumps(obj)}\n")
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m workers.runner", description="Run one pipeline job (JSON) in this process.")
    ap.add_argument("job", type=Path, help="job description (Job.to_dict() as JSON)")
    ap.add_argument("--store", type=Path, required=True, help="artifact store root")
    ap.add_argument("--threads", type=int, default=1, help="CPU threads for the job")
    ap.add_argument("--device", default="auto", help="auto | cpu | cuda")
    args = ap.parse_args(argv)
    job = json.loads(args.job.read_text())
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format=f"[{job['id']}] %(message)s")

    def progress(fraction: float, message: str = "") -> None:
        _emit("PROGRESS", {"fraction": float(fraction), "message": str(message)})

    try:
        manifest = execute_job(job, Store(args.store), progress, threads=args.threads, device=args.device)
    except CorruptArtifactError as e:
        sys.stderr.write(f"ERROR {e}\n")
        return EXIT_CORRUPT_INPUT
    except OSError as e:
        if e.errno not in (errno.ENOSPC, errno.EDQUOT):
            traceback.print_exc()
        sys.stderr.write(f"ERROR {disk_message(e, args.store)}\n")
        return EXIT_STAGE_FAILED
    except Exception as e:
        traceback.print_exc()
        sys.stderr.write(f"ERROR {type(e).__name__}: {e}\n")
        return EXIT_STAGE_FAILED
    _emit("RESULT", {k: manifest.get(k) for k in ("key", "id", "duration_s", "summary")})
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    sys.exit(main())
