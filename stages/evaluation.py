"""The evaluation-stage template: every family's sweep / plan stage is these five steps.

    check_choice("method", p.method, METHODS)              # 1. a one-line error for a bad choice
    b = resolve_budget(defaults, p.budget)                  # 2. the matrix axis overrides the fields
    trials, split, key = <the family's trials of this d / band>   # 3. select (validation or test)
    job = Evaluation(describe, run=..., write=...)          # 4. the family's hwm call, seeded per
                                                            #    trial from ctx.seed (hwm.eval.trial_seeds)
    return run_evaluation(ctx, job)                         # 5. timed, host recorded, results written

The template owns the order, the timing, the host record and the log line; the family owns what
its trials, planners and results are (tests/toy_family runs a new family through it end to end).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping

from stages.api import JobContext
from stages.host import host_description


def check_choice(what: str, value: Any, allowed: Iterable[Any]) -> None:
    """A param that names one of a fixed set: the one-line error names the set."""
    allowed = tuple(allowed)
    if value not in allowed:
        raise ValueError(f"{what} must be one of {list(allowed)}, got {value!r}")


def resolve_budget(defaults: Mapping[str, int], overrides: Mapping[str, Any],
                   allowed: Iterable[str] | None = None) -> dict[str, int]:
    """The budget fields after the matrix's `budget` overrides (keys outside `allowed`, default
    the defaults' own, are refused in one line)."""
    allowed = set(defaults) if allowed is None else set(allowed)
    unknown = set(overrides) - allowed
    if unknown:
        raise ValueError(f"unknown budget keys {sorted(unknown)}; use {sorted(allowed)}")
    return {**defaults, **{k: int(v) for k, v in overrides.items()}}


@dataclass
class Evaluation:
    """One evaluation job as its family builds it."""

    describe: str  # the log line: method, d or band, trial count and split, budget
    run: Callable[[Callable[..., None]], Any]  # run(progress) -> the family's closed-loop result
    write: Callable[[Any, dict, float], dict]  # write(result, host, wall_s) -> the job's summary (writes results.json)
    close: Callable[[], None] = lambda: None  # release what `run` holds (renderers), whatever happened


def host_record(device: str = "cpu") -> dict:
    """Where the timings were measured: CPU, cores, host, threads, device (and GPU)."""
    import torch

    host = {**host_description(), "threads": torch.get_num_threads(), "device": device}
    if device == "cuda":
        host["gpu"] = torch.cuda.get_device_name()
    return host


def run_evaluation(ctx: JobContext, job: Evaluation, device: str = "cpu") -> dict:
    import time

    ctx.log.info("%s", job.describe)
    t0 = time.perf_counter()
    try:
        result = job.run(lambda f, m="": ctx.progress(f, m))
    finally:
        job.close()
    return job.write(result, host_record(device), time.perf_counter() - t0)
