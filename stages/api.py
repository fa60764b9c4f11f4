"""The contract between the pipeline engine and a stage.

A stage module (``stages/<name>.py``) defines, at the top:

    @dataclass
    class Params:            # typed params, one comment per field; pipeline.yaml only overrides
        n_episodes: int = 10  # episodes per shard
        ...

    def run(p: Params, ctx: JobContext) -> dict | None:
        ...                   # read ctx.inputs, write files into ctx.out, return a small summary

Rules the engine relies on:
- Top-level imports are light (stdlib, ``stages.api``): ``hwm run`` imports stage modules to read
  ``Params`` and must answer in well under a second, so torch, mujoco, ... are imported inside
  ``run``. (A test checks this.)
- ``run`` writes only into ``ctx.out`` (committed atomically by the engine when ``run`` returns)
  and ``ctx.scratch`` (kept across crashes of the same job key, for resumable checkpoints).
- Randomness comes from ``ctx.seed`` (derived from the job key) so the same key reproduces.
- The returned dict (JSON-able, small) is stored in the artifact manifest as ``summary``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable


@dataclass(frozen=True)
class InputArtifact:
    """One finished, hash-verified artifact of an upstream job, materialised on this machine."""

    stage: str  # upstream stage name as written in pipeline.yaml
    key: str  # upstream job key (hex sha256)
    path: Path  # directory holding the artifact's files
    params: dict[str, Any]  # the upstream job's resolved params (matrix values included)
    summary: dict[str, Any] = field(default_factory=dict)  # what the upstream run() returned

    def file(self, name: str) -> Path:
        p = self.path / name
        if not p.exists():
            raise FileNotFoundError(f"artifact {self.stage}/{self.key[:12]} has no file {name!r}")
        return p


def _no_progress(fraction: float, message: str = "") -> None:
    return None


@dataclass
class JobContext:
    key: str  # this job's key (hex sha256)
    stage: str  # stage name in pipeline.yaml
    seed: int  # 63-bit seed derived from the key: the only source of randomness
    out: Path  # write outputs here (a temporary directory, committed atomically on success)
    scratch: Path  # survives a crash of the same key (checkpoints); removed after success
    inputs: dict[str, list[InputArtifact]]  # upstream stage name -> its artifacts (one per job)
    threads: int = 1  # CPU threads this job may use (set torch.set_num_threads with it)
    device: str = "cpu"  # resolved device for this job ("cpu" or "cuda")
    files: dict[str, Path] = field(default_factory=dict)  # file-valued params -> local copy
    progress: Callable[..., None] = _no_progress  # progress(fraction in [0,1], message)
    log: logging.Logger = field(default_factory=lambda: logging.getLogger("hwm.stage"))

    def one(self, stage: str) -> InputArtifact:
        """The single artifact of an upstream stage without a matrix."""
        arts = self.inputs.get(stage)
        if not arts:
            raise KeyError(f"stage {self.stage!r} has no input from {stage!r}; add it to deps in pipeline.yaml")
        if len(arts) != 1:
            raise ValueError(f"input {stage!r} has {len(arts)} artifacts (a matrix stage); use ctx.inputs[{stage!r}]")
        return arts[0]
