"""The report's inputs: artifact directories read into records (sweep, training, layouts).

A missing or unreadable file does not raise: it is recorded on the record, so the report can say
what is missing instead of failing for a partial sweep.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hwm.maze.results import SweepResults


@dataclass
class SweepRecord:
    """One sweep artifact: its key, the job's params, and its results.json (or why not)."""

    key: str
    params: dict[str, Any] = field(default_factory=dict)
    results: SweepResults | None = None
    error: str | None = None  # why results are missing / unreadable


@dataclass
class TrainingRecord:
    """One training artifact (low level: train_pldm, high level: train_hwm)."""

    key: str
    metrics: dict[str, np.ndarray] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)  # files that were absent or unreadable


def load_sweep_dir(path: Path, key: str, params: dict[str, Any] | None = None) -> SweepRecord:
    """The sweep artifact's record; an absent or malformed results.json becomes its ``error``."""
    rec = SweepRecord(key=key, params=dict(params or {}))
    try:
        rec.results = SweepResults.from_json((Path(path) / "results.json").read_text())
    except FileNotFoundError:
        rec.error = "no results.json"
    except ValueError as e:  # the one-line reason, e.g. "results.json: missing field 'planner'"
        rec.error = str(e)
    return rec


def load_training_dir(path: Path, key: str) -> TrainingRecord:
    rec = TrainingRecord(key=key)
    path = Path(path)
    try:
        with np.load(path / "metrics.npz", allow_pickle=False) as z:
            rec.metrics = {k: z[k] for k in z.files if z[k].ndim == 1 and np.issubdtype(z[k].dtype, np.number)}
    except FileNotFoundError:
        rec.missing.append("metrics.npz")
    except (ValueError, OSError) as e:
        rec.missing.append(f"metrics.npz ({e})")
    try:
        d = json.loads((path / "diagnostics.json").read_text())
        rec.diagnostics = d if isinstance(d, dict) else {}
    except FileNotFoundError:
        rec.missing.append("diagnostics.json")
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        rec.missing.append(f"diagnostics.json ({e})")
    return rec


def load_layouts_file(path: Path) -> dict[str, Any] | None:
    try:
        d = json.loads(Path(path).read_text())
    except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return d if isinstance(d, dict) else None
