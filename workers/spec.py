"""Reading pipeline.yaml: schema, validation with file:line errors, profiles, matrices, --set.

``load_pipeline`` returns a ``workers.pipeline.Pipeline`` (stages and their jobs and keys).

A stage is (DVC's words) cmd + deps + params + outs. Here:

    stages:
      datagen:
        entry: stages.maze.datagen:run      # module:function; the module's ``Params`` types the params
        deps: [layouts]                # upstream stages; their artifacts arrive in ctx.inputs
        params: {episodes_per_layout: 4}
        matrix: {shard: [0, 1, 2]}     # one job per combination (params override)
        outs: [episodes.mcap, episodes.npz]
        resources: {cpu: 1, gpu: 0}
        timeout: 3600                  # seconds; a longer run is killed and failed
        publish: reports               # the CLI copies the finished artifact here
        partial_inputs: true           # ``hwm report`` may build it from the inputs stored so far
    profiles:
      quick: {datagen: {params: {...}, matrix: {...}}}

Everything is checked before anything runs; a problem is a ``PipelineError`` whose message is
one line: ``pipeline.yaml:12: stages.maze.datagen.params.n_epsiodes: unknown param ...; fix: ...``.
"""
from __future__ import annotations

import graphlib
import math
import types
import typing
from pathlib import Path
from typing import Any, Callable

import jsonschema
import yaml

from workers.codedigest import REPO_ROOT
from workers.pipeline import Pipeline, PipelineError, StageSpec, import_entry, params_defaults, params_fields
from workers.profiles import profile_overrides
from workers.safe_yaml import load_yaml_with_lines, safe_load

PROFILES_DEFAULT = "small"
# Limits that keep a hostile or mistyped pipeline.yaml / --set from exhausting memory or time while
# it is parsed and expanded (a YAML alias bomb, {range: 10**12}, a product of long axes).
MAX_FILE_BYTES = 1 << 20
MAX_JOBS_PER_STAGE = 10_000

# a matrix axis: an explicit list, or {range: N} for 0..N-1 (e.g. shards)
MATRIX_VALUES = {"oneOf": [
    {"type": "array", "minItems": 1},
    {"type": "object", "required": ["range"], "additionalProperties": False,
     "properties": {"range": {"type": "integer", "minimum": 1, "maximum": MAX_JOBS_PER_STAGE}}},
]}

# a matrix: one mapping of axes (their product), or a list of such mappings (the union of
# their products, e.g. flat and hierarchical budgets that do not cross)
MATRIX = {"oneOf": [
    {"type": "object", "additionalProperties": MATRIX_VALUES},
    {"type": "array", "minItems": 1, "items": {"type": "object", "minProperties": 1, "additionalProperties": MATRIX_VALUES}},
]}

# what a profile may override of a stage
OVERRIDABLE: dict[str, Any] = {
    "params": {"type": "object"},
    "matrix": MATRIX,
    "timeout": {"type": "number", "exclusiveMinimum": 0},
    "resources": {"type": "object", "additionalProperties": False,
                  "properties": {"cpu": {"type": "integer", "minimum": 1}, "gpu": {"type": "integer", "minimum": 0}}},
}

SCHEMA: dict[str, Any] = {
    "type": "object",
    "additionalProperties": False,
    "required": ["version", "stages"],
    "properties": {
        "version": {"const": 1},
        "description": {"type": "string"},
        "seed": {"type": "integer", "minimum": 0},
        "stages": {
            "type": "object",
            "minProperties": 1,
            "propertyNames": {"pattern": "^[a-z][a-z0-9_]*$"},
            "additionalProperties": {"type": "object", "additionalProperties": False, "required": ["entry"], "properties": {
                "description": {"type": "string"},
                "entry": {"type": "string", "pattern": r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$"},
                "deps": {"type": "array", "items": {"type": "string"}, "uniqueItems": True},
                "outs": {"type": "array", "items": {"type": "string"}},
                "publish": {"type": "string", "minLength": 1},
                "partial_inputs": {"type": "boolean"},
                **OVERRIDABLE,
            }},
        },
        # an experiment family: the stages that make its results (`hwm run --family NAME`, `make all FAMILY=NAME`)
        "families": {"type": "object", "propertyNames": {"pattern": "^[a-z][a-z0-9_]*$"}, "additionalProperties": {
            "type": "object", "additionalProperties": False, "required": ["stages"], "properties": {
                "description": {"type": "string"},
                # optional: run only when named (`--family NAME`), not by a plain `hwm run` (the analyses)
                "optional": {"type": "boolean"},
                "stages": {"type": "array", "minItems": 1, "items": {"type": "string"}, "uniqueItems": True}}}},
        "profiles": {"type": "object", "additionalProperties": {
            "type": ["object", "null"],
            # extends: another profile whose stage overrides this one starts from (its own replace them
            # field by field; params merge key by key)
            "properties": {"description": {"type": "string"}, "extends": {"type": "string"}},
            "additionalProperties": {"type": "object", "additionalProperties": False, "properties": OVERRIDABLE},
        }},
    },
}


# --- param types ---------------------------------------------------------------------------

def check_value(value: Any, hint: Any) -> Any:
    """Return ``value`` converted to ``hint`` (int → float, list → tuple) or raise TypeError."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if hint is Any:
        return _finite(value)
    if origin in (typing.Union, types.UnionType):
        for a in args:
            try:
                return check_value(value, a)
            except TypeError:
                continue
        raise TypeError(f"expected {_type_name(hint)}, got {value!r}")
    if hint is type(None):
        if value is None:
            return None
        raise TypeError(f"expected null, got {value!r}")
    if origin is typing.Literal:
        if value in args:
            return value
        raise TypeError(f"expected one of {list(args)}, got {value!r}")
    if hint in (bool, str):
        if isinstance(value, hint):
            return value
        raise TypeError(f"expected {'true/false' if hint is bool else 'a string'}, got {value!r}")
    if hint in (int, float):  # a bool is an int to Python, not to a pipeline
        if isinstance(value, bool) or not isinstance(value, int if hint is int else (int, float)):
            raise TypeError(f"expected {'an integer' if hint is int else 'a number'}, got {_clip(value)}")
        if hint is int and abs(value) >= 2**63:
            raise TypeError(f"expected a 64-bit integer, got {_clip(value)}")
        if hint is float and not math.isfinite(value):
            raise TypeError(f"expected a finite number, got {value!r}")
        return float(value) if hint is float else value
    if origin in (list, tuple) or hint in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise TypeError(f"expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise TypeError(f"expected a list of {len(args)} items, got {value!r}")
            return [check_value(v, a) for v, a in zip(value, args)]
        item = args[0] if args else Any
        return [check_value(v, item) for v in value]
    if origin is dict or hint is dict:
        if not isinstance(value, dict):
            raise TypeError(f"expected a mapping, got {value!r}")
        vt = args[1] if len(args) == 2 else Any
        return {str(k): check_value(v, vt) for k, v in value.items()}
    raise TypeError(f"unsupported param type {hint!r}")


def _finite(value: Any) -> Any:
    """An untyped (Any) param: no NaN or infinity anywhere inside (job keys are strict JSON)."""
    if isinstance(value, float) and not math.isfinite(value):
        raise TypeError(f"expected finite numbers, got {value!r}")
    for v in value.values() if isinstance(value, dict) else value if isinstance(value, (list, tuple)) else ():
        _finite(v)
    return value


def _clip(value: Any, n: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= n else text[:n] + "..."


def _type_name(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")


# --- loading -----------------------------------------------------------------------------------

def parse_set(expr: str) -> tuple[str, str, Any]:
    """``stage.param=value`` → (stage, param, YAML-parsed value)."""
    if "=" not in expr or "." not in expr.split("=", 1)[0]:
        raise PipelineError(f"--set {expr!r}: expected STAGE.PARAM=VALUE, e.g. --set trials.file=my_trials.json")
    lhs, raw = expr.split("=", 1)
    stage, param = lhs.split(".", 1)
    try:
        return stage, param, safe_load(raw, lambda n: f"--set {lhs}") if raw != "" else ""
    except yaml.YAMLError:
        return stage, param, raw  # not YAML: the plain string


def load_pipeline(path: Path | str = "pipeline.yaml", profile: str | None = None,
                  sets: list[str] | tuple[str, ...] = (), seed: int | None = None,
                  default_timeout_s: float = 0.0) -> Pipeline:
    """``default_timeout_s``: the per-job limit of stages without their own ``timeout`` (0: none)."""
    path = Path(path)
    data, err = _read(path)
    raw_stages: dict[str, dict] = data["stages"]
    profiles: dict[str, dict] = {k: (v or {}) for k, v in (data.get("profiles") or {}).items()}
    profile = profile or PROFILES_DEFAULT
    if profile not in profiles and profile != "default":
        known = ", ".join(sorted(profiles)) or "none defined"
        raise PipelineError(f"{path}: unknown profile {profile!r}; known profiles: {known}")
    _check_references(raw_stages, profiles, err, data.get("families") or {})
    prof = profile_overrides(profiles, profile, err)
    order = _topological_order(raw_stages, err)
    overrides = _overrides(sets, raw_stages)
    code_roots = tuple(dict.fromkeys([path.resolve().parent, REPO_ROOT]))
    stages = {name: _stage_spec(name, raw_stages[name], prof.get(name, {}), profile, overrides.get(name, {}),
                                code_roots, err, default_timeout_s) for name in order}
    families = {name: tuple(f["stages"]) for name, f in (data.get("families") or {}).items()}
    optional = tuple(name for name, f in (data.get("families") or {}).items() if f.get("optional"))
    return Pipeline(path=path, profile=profile, seed=int(seed if seed is not None else data.get("seed", 0)),
                    stages=stages, code_roots=code_roots, families=families, optional_families=optional)


def _read(path: Path) -> tuple[dict, Callable[[tuple, str], PipelineError]]:
    """(the parsed, schema-checked file; err(yaml path, message) -> a PipelineError at its line)."""
    fname = str(path)
    try:
        if path.stat().st_size > MAX_FILE_BYTES:
            raise PipelineError(f"{fname}: {path.stat().st_size} bytes; a pipeline file is at most {MAX_FILE_BYTES} "
                                "bytes (put data in files that stages read)")
        text = path.read_text()
    except FileNotFoundError:
        raise PipelineError(f"{fname}: no such file; pass --pipeline FILE or run from the repository root") from None
    except UnicodeDecodeError:
        raise PipelineError(f"{fname}:1: not a text file; pipeline.yaml must be UTF-8 YAML") from None
    data, lines = load_yaml_with_lines(text, fname)
    if data is None:
        raise PipelineError(f"{fname}:1: empty file; it needs at least 'version: 1' and 'stages:'")

    def at(path_: tuple) -> int:
        while path_ and path_ not in lines:
            path_ = path_[:-1]
        return lines.get(path_, 1)

    def err(path_: tuple, msg: str) -> PipelineError:
        dotted = ".".join(str(p) for p in path_) or "(top level)"
        return PipelineError(f"{fname}:{at(path_)}: {dotted}: {msg}")

    if not isinstance(data, dict):
        raise err((), "the file must be a mapping with 'version' and 'stages'")
    errors = sorted(jsonschema.Draft202012Validator(SCHEMA).iter_errors(data),
                    key=lambda e: (len(e.absolute_path), at(tuple(e.absolute_path))))
    if errors:
        raise _schema_error(errors[0], err)
    return data, err


def _schema_error(e: jsonschema.ValidationError, err) -> PipelineError:
    while e.validator in ("oneOf", "anyOf") and e.context:  # name the alternative that nearly fit
        e = max(e.context, key=lambda c: (len(c.absolute_path), c.validator != "type"))
    p = tuple(e.absolute_path)
    if e.validator == "additionalProperties":
        extra = sorted(set(e.instance) - set(e.schema.get("properties", {})))
        allowed = ", ".join(sorted(e.schema.get("properties", {}))) or "none"
        return err(p + (extra[0],), f"unknown key {extra[0]!r}; allowed here: {allowed}")
    if e.validator == "required":
        return err(p, f"{e.message}; add it")
    if e.validator == "const" and p == ("version",):
        return err(p, f"unsupported version {e.instance!r}; this hwm reads version: 1")
    return err(p, f"{e.message}")


def _check_references(raw_stages: dict[str, dict], profiles: dict[str, dict], err, families: dict) -> None:
    """Every dep and every family's stage names a stage; every profile overrides only stages that exist."""
    for fname, fam in families.items():
        for i, s in enumerate(fam["stages"]):
            if s not in raw_stages:
                raise err(("families", fname, "stages", i), f"family {fname!r} names unknown stage {s!r}")
    for name, st in raw_stages.items():
        for i, d in enumerate(st.get("deps", [])):
            if d not in raw_stages:
                raise err(("stages", name, "deps", i), f"unknown stage {d!r}; define it under stages or remove the dep")
    for pname, pbody in profiles.items():
        for sname in pbody:
            if sname not in ("description", "extends") and sname not in raw_stages:
                raise err(("profiles", pname, sname), f"profile {pname!r} overrides unknown stage {sname!r}")


def _overrides(sets, raw_stages: dict[str, dict]) -> dict[str, dict[str, Any]]:
    overrides: dict[str, dict[str, Any]] = {}
    for expr in sets:
        sname, pname, value = parse_set(expr)
        if sname not in raw_stages:
            raise PipelineError(f"--set {expr}: unknown stage {sname!r}; stages: {', '.join(raw_stages)}")
        overrides.setdefault(sname, {})[pname] = value
    return overrides


def _stage_params_cls(name: str, entry: str, code_roots, err) -> tuple[type, Any, dict]:
    """(Params class, the module's ``validate(params, matrix) -> str | None`` or None, its fields)."""
    try:
        module, _ = import_entry(entry, code_roots)
        params_cls, validate = module.Params, getattr(module, "validate", None)
    except ModuleNotFoundError as e:
        raise err(("stages", name, "entry"), f"cannot import {entry.split(':')[0]!r} ({e}); fix the module path") from None
    except AttributeError:
        raise err(("stages", name, "entry"), f"{entry!r}: module has no 'Params' dataclass or no function {entry.split(':')[1]!r}") from None
    except Exception as e:  # a stage module that fails at import is a code bug; name it
        raise err(("stages", name, "entry"), f"importing {entry!r} failed: {type(e).__name__}: {e}") from None
    fields = params_fields(params_cls)
    for k, (_, f) in fields.items():
        if bad := [s for s in (f.metadata.get("when") or {}) if s not in fields]:
            raise err(("stages", name, "entry"), f"{entry.split(':')[0]}.Params.{k} is used 'when' {bad[0]!r} "
                                                 "has some value, but there is no such param")
    return params_cls, validate, fields


def _merged_params(name: str, entry: str, fields: dict, defaults: dict, layers, overrides: dict, err) -> dict:
    """defaults < stage params < profile params < --set, each value checked against its type."""
    def at_set(path: tuple, msg: str) -> PipelineError:  # a --set value has no line in the file
        return PipelineError(f"--set {name}.{path[-1]}: {msg}")

    params = dict(defaults)
    for base, layer, error in [(base, layer, err) for base, layer in layers] + [((), overrides, at_set)]:
        for k, v in layer.items():
            if k not in fields:
                raise error(base + (k,), f"unknown param {k!r} of {entry.split(':')[0]}.Params; known: {', '.join(fields)}")
            try:
                params[k] = check_value(v, fields[k][0])
            except TypeError as e:
                raise error(base + (k,), f"{e} for param {k!r}") from None
    return params


def _matrix(raw_matrix, mbase: tuple, fields: dict, err) -> list[dict[str, list[Any]]]:
    """A matrix (one block or a list of blocks: a union of products) with checked values."""
    blocks = [(mbase, raw_matrix)] if isinstance(raw_matrix, dict) else [(mbase + (i,), b) for i, b in enumerate(raw_matrix)]
    matrix: list[dict[str, list[Any]]] = []
    for bbase, block in blocks:
        axes: dict[str, list[Any]] = {}
        for k, values in block.items():
            if isinstance(values, dict):
                values = list(range(values["range"]))
            if k not in fields:
                raise err(bbase + (k,), f"matrix over unknown param {k!r}; known: {', '.join(fields)}")
            try:
                axes[k] = [check_value(v, fields[k][0]) for v in values]
            except TypeError as e:
                raise err(bbase + (k,), f"{e} in matrix values of {k!r}") from None
        if axes:
            matrix.append(axes)
    if sum(math.prod(len(v) for v in axes.values()) for axes in matrix) > MAX_JOBS_PER_STAGE:
        raise err(mbase, f"the matrix expands to more than {MAX_JOBS_PER_STAGE} jobs; split the stage or "
                         "shorten its axes")
    return matrix


def _stage_spec(name: str, st: dict, pprof: dict, profile: str, overrides: dict, code_roots, err,
                default_timeout_s: float) -> StageSpec:
    entry = st["entry"]
    params_cls, validate, fields = _stage_params_cls(name, entry, code_roots, err)
    layers = [(("stages", name, "params"), st.get("params") or {}),
              (("profiles", profile, name, "params"), pprof.get("params") or {})]
    params = _merged_params(name, entry, fields, params_defaults(params_cls), layers, overrides, err)
    where = pprof if "matrix" in pprof else st  # a profile's matrix replaces the stage's
    mbase: tuple = ("profiles", profile, name, "matrix") if where is pprof else ("stages", name, "matrix")
    matrix = _matrix(where.get("matrix") or {}, mbase, fields, err)
    if validate is not None and (problem := validate(params, matrix)):
        raise err(mbase if matrix else ("stages", name, "params"), problem)
    file_params = [k for k, (_, f) in fields.items() if f.metadata.get("file")]
    for fp in file_params:
        if params.get(fp):
            p = Path(params[fp]).expanduser()
            if not p.is_file():
                raise PipelineError(f"{name}.{fp}={params[fp]!r}: no such file; give the path to an existing file")
            params[fp] = str(p.resolve())
    return StageSpec(name=name, entry=entry, params_cls=params_cls, params=params, matrix=matrix,
                     deps=list(st.get("deps", [])), outs=list(st.get("outs", [])),
                     resources={"cpu": 1, "gpu": 0, **(st.get("resources") or {}), **(pprof.get("resources") or {})},
                     file_params=file_params, publish=str(st.get("publish", "")),
                     timeout_s=float(pprof.get("timeout") or st.get("timeout") or default_timeout_s or 0),
                     partial_inputs=bool(st.get("partial_inputs", False)))


def _topological_order(raw_stages: dict[str, dict], err) -> list[str]:
    """Stages in dependency order (each after the stages it depends on); a cycle is an error."""
    try:
        return list(graphlib.TopologicalSorter({n: st.get("deps", []) for n, st in raw_stages.items()}).static_order())
    except graphlib.CycleError as e:
        cycle = e.args[1][::-1]  # graphlib lists each stage before one that depends on it
        raise err(("stages", cycle[0], "deps"), f"dependency cycle {' -> '.join(cycle)}; remove one of these deps") from None
