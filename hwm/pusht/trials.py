"""Push-T evaluation trials: the `hwm-pusht-trials/1` JSON format and how trials are drawn.

The paper (§4.2, after DINO-WM) evaluates start–goal pairs d ∈ {25, 50, 75} env steps apart on
validation trajectories: the start is the state at step t of a held-out trajectory, the goal the
state at step t + d of the same one, so every goal is reachable in d steps.

    {"format": "hwm-pusht-trials/1",
     "trials": [{"id": 0, "d": 75, "start_qpos": [ax, ay, bx, by, angle], "start_qvel": [vx, vy],
                 "goal_qpos": [ax, ay, bx, by, angle],
                 "via_every": 25, "via_qpos": [[...5], [...5]]}]}

`via_qpos` (optional): the same trajectory's states every `via_every` steps strictly between start
and goal (t + 25, t + 50 for d = 75): the demonstration's own subgoals, for the ladder rows that
hand a planner perfect subgoals (hwm.planners.subgoals).

Validation and test trials come from disjoint halves of the held-out episodes (`split_episodes`):
whatever is chosen by looking at success is chosen on validation trials, and tables report test
trials (hwm.analysis.selection); the file's `meta.split` says which half it holds.

Coordinates are the table's (``hwm.pusht.env``): x right, y down, 0..512; angles in radians.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "hwm-pusht-trials/1"
DEFAULT_DISTANCES = (25, 50, 75)


class PushTTrialsError(ValueError):
    """A trials file that cannot be used; the message is one line naming the problem."""


@dataclass(frozen=True)
class PushTTrial:
    d: int  # env steps between start and goal on the source trajectory
    start_qpos: tuple[float, ...]  # (5,)
    start_qvel: tuple[float, float]
    goal_qpos: tuple[float, ...]  # (5,)
    id: int = 0
    via_every: int = 0  # env steps between the demonstration's subgoals (0: none recorded)
    via_qpos: tuple[tuple[float, ...], ...] = ()  # (n, 5) states at t + via_every·k, 0 < via_every·k < d

    def to_json(self) -> dict[str, Any]:
        via = {"via_every": self.via_every, "via_qpos": [list(q) for q in self.via_qpos]} if self.via_every else {}
        return {"id": self.id, "d": self.d, "start_qpos": list(self.start_qpos),
                "start_qvel": list(self.start_qvel), "goal_qpos": list(self.goal_qpos), **via}


def sample_trials(qpos: np.ndarray, qvel: np.ndarray, per_distance: int, seed: int,
                  distances=DEFAULT_DISTANCES, min_block_motion: float = 10.0, via_every: int = 0) -> list[PushTTrial]:
    """From validation trajectories qpos (E, T+1, 5), qvel (E, T+1, 2): per d, `per_distance`
    (start, start + d) pairs, episodes used round-robin, t uniform. A pair whose block moved less
    than `min_block_motion` (position, or angle in the same units: 1 rad = 100) is re-drawn, so a
    trial is never solved by standing still. `via_every` > 0 records the states in between."""
    rng = np.random.default_rng(seed)
    E, T1 = qpos.shape[:2]
    trials: list[PushTTrial] = []
    for d in distances:
        if d >= T1:
            raise PushTTrialsError(f"d = {d} needs trajectories longer than their {T1 - 1} steps")
        made = tries = 0
        while made < per_distance:
            e, t = (made + tries) % E, int(rng.integers(0, T1 - d))
            s, g = qpos[e, t], qpos[e, t + d]
            moved = max(float(np.linalg.norm(g[2:4] - s[2:4])), 100 * abs(math.remainder(float(g[4] - s[4]), 2 * math.pi)))
            if moved < min_block_motion and tries < 50 * per_distance:
                tries += 1
                continue
            via = tuple(tuple(map(float, qpos[e, t + k])) for k in range(via_every, d, via_every)) if via_every else ()
            trials.append(PushTTrial(d, tuple(map(float, s)), tuple(map(float, qvel[e, t])), tuple(map(float, g)),
                                     id=len(trials), via_every=via_every, via_qpos=via))
            made += 1
    return trials


SPLITS = ("validation", "test")


def split_episodes(n_episodes: int, split: str) -> np.ndarray:
    """The held-out episodes' indices of one split: validation the first half, test the rest."""
    if split not in SPLITS:
        raise PushTTrialsError(f"split must be one of {list(SPLITS)}, got {split!r}")
    if n_episodes < 2:
        raise PushTTrialsError(f"{n_episodes} held-out episode(s) cannot be split into validation and test; generate more")
    half = n_episodes // 2
    return np.arange(0, half) if split == "validation" else np.arange(half, n_episodes)


def read_split(path: Path) -> str:
    """The split a trials file was drawn from (its meta.split), or "unknown"."""
    doc = json.loads(Path(path).read_text(encoding="utf-8"))
    meta = doc.get("meta") if isinstance(doc, dict) else None
    split = meta.get("split") if isinstance(meta, dict) else None
    return split if split in SPLITS else "unknown"


def save_trials(path: Path, trials: list[PushTTrial], meta: dict | None = None) -> None:
    doc = {"format": FORMAT, "trials": [t.to_json() for t in trials], **({"meta": meta} if meta else {})}
    Path(path).write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")


def load_trials(path: Path) -> list[PushTTrial]:
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"), parse_constant=_no_constant)
    except (UnicodeDecodeError, json.JSONDecodeError, ValueError) as e:
        raise PushTTrialsError(f"{path}: not a JSON trials file ({str(e).splitlines()[0]})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise PushTTrialsError(f"{path}: expected \"format\": \"{FORMAT}\"")
    out = []
    for i, t in enumerate(doc.get("trials") or []):
        where = f"{path}: trials[{i}]"
        if not isinstance(t, dict):
            raise PushTTrialsError(f"{where}: expected an object, got {type(t).__name__}")
        try:
            via = t.get("via_qpos", [])
            if not isinstance(via, list):
                raise TypeError(f"via_qpos must be a list, got {type(via).__name__}")
            trial = PushTTrial(int(t["d"]), _numbers(t["start_qpos"], 5, where), _numbers(t["start_qvel"], 2, where),
                               _numbers(t["goal_qpos"], 5, where), id=int(t.get("id", i)),
                               via_every=int(t.get("via_every", 0)), via_qpos=tuple(_numbers(q, 5, where) for q in via))
        except (KeyError, TypeError) as e:
            raise PushTTrialsError(f"{where}: missing or malformed field ({e})") from None
        out.append(trial)
    if not out:
        raise PushTTrialsError(f"{path}: no trials")
    return out


def _no_constant(name: str):
    raise ValueError(f"{name} is not a number a trials file may hold")


def _numbers(v, n: int, where: str) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        raise PushTTrialsError(f"{where}: expected a list of {n} numbers, got {str(v)[:60]}")
    return tuple(float(x) for x in v)
