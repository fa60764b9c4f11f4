"""The run's model: stages, their jobs (one per matrix point) and the jobs' content-addressed keys.

A job's key is the sha256 of its stage, entry, code digest (``workers.codedigest``), the params it
reads (``used_params``), its inputs' keys and the pipeline seed; its seed derives from the key.
``workers.spec.load_pipeline`` builds a ``Pipeline`` from pipeline.yaml.
"""
from __future__ import annotations

import dataclasses
import hashlib
import importlib
import itertools
import json
import sys
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from workers.codedigest import code_digest, safe_code_roots


# The one param name the engine owns. A stage with ``partial_inputs: true`` whose Params has a field
# of this name (``dict[str, list[dict]]``), built by ``hwm report`` while some inputs are missing,
# gets there every planned upstream job's matrix point by upstream stage, so it can list what is
# missing; in a normal run it keeps its default.
EXPECTED_INPUTS = "expected_inputs"


class PipelineError(Exception):
    """A problem with pipeline.yaml or the command line; the message is one line."""


def import_entry(entry: str, code_roots=()) -> tuple[Any, Any]:
    """(stage module, its function) of ``entry`` ("module:function"), with the ``code_roots`` that
    exist here, and only others cannot write (``safe_code_roots``), first on sys.path."""
    for root in reversed([str(r) for r in safe_code_roots(code_roots)]):
        if root not in sys.path:
            sys.path.insert(0, root)
    module_name, func_name = entry.split(":")
    module = importlib.import_module(module_name)
    return module, getattr(module, func_name)


def params_fields(params_cls: type) -> dict[str, tuple[Any, dataclasses.Field]]:
    hints = typing.get_type_hints(params_cls)
    return {f.name: (hints[f.name], f) for f in dataclasses.fields(params_cls)}


def used_params(params_cls: type, params: dict[str, Any]) -> dict[str, Any]:
    """The params a job reads. A field declared with ``metadata={"when": {"method": ("flat",)}}``
    is read only when each named param has one of the listed values; otherwise it stays out of
    the job (the stage sees its default) and so out of the key: changing a hierarchical-only
    param does not re-run the flat jobs. A param given at its default value is left out too (the
    default is in the code digest): `replicate: 0` is the job that names no replicate."""
    fields = params_fields(params_cls)
    defaults = {k: canonical_json(v) for k, v in params_defaults(params_cls).items()}
    out = {}
    for k, v in params.items():
        when = fields[k][1].metadata.get("when") if k in fields else None
        if when and any(params.get(sel) not in vals for sel, vals in when.items()):
            continue
        if k in defaults and canonical_json(v) == defaults[k]:
            continue
        out[k] = v
    return out


def params_defaults(params_cls: type) -> dict[str, Any]:
    return json.loads(json.dumps(dataclasses.asdict(params_cls()), default=list))


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


# --- model -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Job:
    key: str  # sha256 of stage, code, params, input keys, seed
    id: str  # human id, unique within a run: "stage" or "stage[k=v,...]"
    stage: str
    entry: str  # "module:function"
    params: dict[str, Any]  # resolved: defaults < pipeline < profile < --set < matrix point
    matrix: dict[str, Any]  # this job's matrix point (subset of params)
    seed: int  # derived from key: the job's only randomness
    deps: tuple[str, ...]  # keys of upstream jobs that must finish first
    inputs: dict[str, list[str]]  # upstream stage -> its job keys (file params as "@param")
    resources: dict[str, int]
    code_digest: str
    outs: tuple[str, ...] = ()  # files the stage declares it writes (checked after run)
    code_roots: tuple[str, ...] = ()  # where the stage module lives (for worker sys.path)
    timeout_s: float = 0.0  # a run longer than this is killed and failed (0: no limit); not in the key
    pipeline_seed: int = 0  # the pipeline's seed (in the key): lets a worker recompute the key from the spec

    _TUPLES = ("deps", "outs", "code_roots")  # lists in a job dict (JSON)

    def to_dict(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), **{f: list(getattr(self, f)) for f in self._TUPLES}}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Job":
        return cls(**{**d, **{f: tuple(d.get(f, ())) for f in cls._TUPLES}})


@dataclass
class StageSpec:
    name: str
    entry: str
    params_cls: type
    params: dict[str, Any]  # merged, validated (matrix keys still at their base value)
    matrix: list[dict[str, list[Any]]]  # union of products; [] = a single job
    deps: list[str]
    outs: list[str]
    resources: dict[str, int]
    file_params: list[str] = field(default_factory=list)
    timeout_s: float = 0.0
    publish: str = ""  # directory (relative to the working directory) the CLI copies the artifact to
    partial_inputs: bool = False  # `hwm report` may run it on the inputs stored so far (see EXPECTED_INPUTS)


@dataclass
class Pipeline:
    path: Path
    profile: str
    seed: int
    stages: dict[str, StageSpec]  # in topological order
    code_roots: tuple[Path, ...]
    families: dict[str, tuple[str, ...]] = dataclasses.field(default_factory=dict)  # name -> its result stages
    optional_families: tuple[str, ...] = ()  # run only when named (--family)
    _jobs: list[Job] | None = None

    def default_selection(self) -> "Pipeline":
        """What a run that names no stage or family runs: every stage but those that only the optional
        families' stages need (the analyses' own trainings and sweeps; the models they share stay)."""
        if not self.optional_families:
            return self
        optional = set(self.select(self.family_stages(list(self.optional_families))).stages)
        return self.select([s for s in self.stages if s not in optional])

    def family_stages(self, names: list[str]) -> list[str]:
        """The stages of the named families (``hwm run --family``)."""
        if unknown := [n for n in names if n not in self.families]:
            known = ", ".join(sorted(self.families)) or "none (add a families: section to the pipeline file)"
            raise PipelineError(f"--family {','.join(unknown)}: unknown family; families: {known}")
        return [s for n in names for s in self.families[n]]

    def select(self, targets: list[str]) -> "Pipeline":
        """Only ``targets`` and what they depend on (``hwm run --only``)."""
        if unknown := [t for t in targets if t not in self.stages]:
            raise PipelineError(f"--only {','.join(unknown)}: unknown stage; stages: {', '.join(self.stages)}")
        keep: set[str] = set()
        todo = list(targets)
        while todo:
            name = todo.pop()
            if name not in keep:
                keep.add(name)
                todo.extend(self.stages[name].deps)
        return dataclasses.replace(self, stages={k: v for k, v in self.stages.items() if k in keep}, _jobs=None)

    def file_inputs(self) -> dict[str, Path]:
        """File-valued params in use: {file-artifact key: local path} (to ingest into the store)."""
        paths = [Path(spec.params[fp]) for spec in self.stages.values() for fp in spec.file_params if spec.params.get(fp)]
        return {file_artifact_key(sha256_of(path)): path for path in paths}

    def jobs(self) -> list[Job]:
        """Expand stages × matrix into jobs, in topological order, keys computed bottom-up.

        A file-valued param enters the key by content (``sha256:...``), never by its path, and
        reaches the job as the input ``@param`` (a one-file artifact, so it travels to workers).
        """
        if self._jobs is not None:
            return self._jobs
        jobs: list[Job] = []
        by_stage: dict[str, list[Job]] = {}
        digests: dict[str, str] = {}
        for name, spec in self.stages.items():
            module = spec.entry.split(":")[0]
            if (digest := digests.get(module)) is None:
                digest = digests[module] = code_digest(self.code_roots, module)
            base_params, file_inputs = dict(spec.params), {}
            for fp in spec.file_params:
                if spec.params.get(fp):  # the file's content, not its path, enters the key
                    content = sha256_of(Path(spec.params[fp]))
                    base_params[fp] = f"sha256:{content}"
                    file_inputs[f"@{fp}"] = [file_artifact_key(content)]
            by_stage[name] = []
            seen: dict[str, str] = {}
            for point in matrix_points(spec.matrix):
                inputs = {d: [j.key for j in by_stage[d] if matches(point, j.matrix)] for d in spec.deps} | file_inputs
                deps = tuple(k for d in spec.deps for k in inputs[d])
                params = used_params(spec.params_cls, {**base_params, **point})
                key = job_key(name, spec.entry, digest, params, inputs, self.seed)
                job_id = name if not point else f"{name}[{','.join(f'{k}={_short(v)}' for k, v in point.items())}]"
                if key in seen:
                    raise PipelineError(f"stage {name!r}: matrix points {seen[key]} and {job_id} differ only in params "
                                        "that stage does not read at that point; drop one from the matrix")
                seen[key] = job_id
                job = Job(key=key, id=job_id, stage=name, entry=spec.entry, params=params, matrix=point,
                          seed=job_seed(key), deps=deps, inputs=inputs, resources=spec.resources,
                          code_digest=digest, outs=tuple(spec.outs), code_roots=tuple(str(r) for r in self.code_roots),
                          timeout_s=spec.timeout_s, pipeline_seed=self.seed)
                by_stage[name].append(job)
                jobs.append(job)
        self._jobs = jobs
        return jobs


def job_key(stage: str, entry: str, code: str, params: dict[str, Any], inputs: dict[str, list[str]], seed: int) -> str:
    """The content address of a job: what it runs (stage, entry, code digest), with what (params,
    input keys) and the pipeline seed. Workers recompute it before running a job (runner.check_job)."""
    return content_key({"stage": stage, "entry": entry, "code": code, "params": params, "inputs": inputs, "seed": seed})


def content_key(obj: Any) -> str:
    """sha256 of ``obj``'s canonical JSON: the key of whatever it describes."""
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()


def manifest_key_problem(key: str, man: dict[str, Any]) -> str | None:
    """Why ``man`` cannot describe artifact ``key`` (None when it can): the key must follow from
    what the manifest says was computed (stage, entry, params, inputs, code digest, pipeline seed),
    so an artifact moved under another key, or a manifest edited to claim other params, fails.
    Manifests from before ``pipeline_seed`` was recorded get the checks that need no seed."""
    if man.get("key") != key:
        return f"its manifest is that of artifact {str(man.get('key'))[:12]} (moved or swapped?)"
    if man.get("stage") == "@file":  # a one-file artifact is addressed by its content
        files = list((man.get("files") or {}).values())
        if len(files) != 1 or file_artifact_key(str(files[0].get("sha256"))) != key:
            return "its file is not the content its key names"
        return None
    try:
        if "partial_of" in man:
            want = content_key({"partial_of": man["partial_of"], "inputs": man["inputs"]})
        elif "pipeline_seed" in man:
            want = job_key(man["stage"], man["entry"], man["code_digest"], man["params"], man["inputs"],
                           int(man["pipeline_seed"]))
        else:
            want = key if man.get("seed") == job_seed(key) else "its seed"
    except (KeyError, TypeError, ValueError) as e:
        return f"its manifest lacks what its key is computed from ({type(e).__name__}: {e})"
    if want != key:
        return (f"its stage, params, inputs and code digest give key {want[:12]}" if want != "its seed"
                else "its seed is not the one its key gives")
    return None


def job_seed(key: str) -> int:
    return int(key[:16], 16) >> 1


def matches(point: dict[str, Any], upstream_point: dict[str, Any]) -> bool:
    """Whether an upstream job is an input of a job at ``point``: a matrix axis both stages have (a
    training seed's ``replicate``, say) pairs the jobs whose values agree; an upstream job is
    otherwise an input of every downstream job (a sweep's report reads every point)."""
    return all(point[k] == upstream_point[k] for k in point.keys() & upstream_point.keys())


def matrix_points(matrix: list[dict[str, list[Any]]]) -> list[dict[str, Any]]:
    """Every point of a matrix (a union of products), in file order, without duplicates."""
    points: list[dict[str, Any]] = []
    seen: set[str] = set()
    for block in matrix or [{}]:
        keys = list(block)
        for values in itertools.product(*(block[k] for k in keys)):
            point = dict(zip(keys, values))
            if (c := canonical_json(point)) not in seen:
                seen.add(c)
                points.append(point)
    return points


def sha256_of(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def file_artifact_key(digest: str) -> str:
    return hashlib.sha256(f"file:{digest}".encode()).hexdigest()


def _short(v: Any) -> str:
    if isinstance(v, dict):
        return "{" + ",".join(f"{k}={_short(x)}" for k, x in v.items()) + "}"
    if isinstance(v, (list, tuple)):
        return "-".join(_short(x) for x in v)
    return str(v)


