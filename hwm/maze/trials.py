"""Evaluation trials for Diverse Maze: the `hwm-maze-trials/1` JSON format and trial sampling.

Format (a user may write one by hand and pass it with `hwm run --set trials.file=FILE`):

    {"format": "hwm-maze-trials/1",
     "layouts": {"L0": ["##########", "#OO#OOOOO#", ... 10 rows of 10]},
     "trials": [{"layout": "L0", "band": [13, 16], "start": [1.5, 1.5], "goal": [8.5, 6.5]}]}

- rows top to bottom, `#` wall, `O` free; every layout is rectangular with a wall border;
- `start` and `goal` are (row, col) in cell units, cell (i, j) spanning [i, i+1) × [j, j+1);
  the start must lie in a free cell, the goal inside the maze and in a free cell; start velocity
  is zero. `hwm.maze.env.cell_to_world` converts to MuJoCo coordinates;
- `band` [lo, hi] (optional: defaults to [d, d] with d the BFS cell distance start -> goal);
- optional fields: `distance` (BFS cell distance, filled in on load), `id`; top-level `meta`.

Sampling (notes/diverse-maze.md): per band, `trials_per_band` trials over the test layouts used
cyclically; start = a random recorded probe state of that layout (velocity set to 0); goal
cell uniform over cells whose BFS distance from the start cell lies in the band (the farthest
cells if none does); goal position uniform in the cell with a quarter-cell margin.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hwm.maze.layouts import FREE, WALL, bfs_distances, to_walls
from hwm.maze.env import cell_to_world

FORMAT = "hwm-maze-trials/1"
DEFAULT_BANDS = ((5, 8), (9, 12), (13, 16))


class TrialsError(ValueError):
    """A trials file that cannot be used; the message is one line naming the problem."""


@dataclass(frozen=True)
class Trial:
    layout: str  # key into Trials.layouts
    band: tuple[int, int]  # BFS distance band [lo, hi] the trial was drawn for
    start: tuple[float, float]  # (row, col) cell units, zero start velocity
    goal: tuple[float, float]  # (row, col) cell units
    distance: int  # BFS cell distance from the start cell to the goal cell
    id: int = 0

    def start_xy(self, shape: tuple[int, int] = (10, 10)) -> np.ndarray:
        """Start position in MuJoCo world coordinates (the env's qpos)."""
        return cell_to_world(self.start, shape)

    def goal_xy(self, shape: tuple[int, int] = (10, 10)) -> np.ndarray:
        return cell_to_world(self.goal, shape)

    def to_json(self) -> dict[str, Any]:
        return {"id": self.id, "layout": self.layout, "band": list(self.band), "start": list(self.start),
                "goal": list(self.goal), "distance": self.distance}


@dataclass
class Trials:
    layouts: dict[str, list[str]]
    trials: list[Trial]
    meta: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"format": FORMAT, "meta": self.meta, "layouts": self.layouts,
                "trials": [t.to_json() for t in self.trials]}

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1) + "\n")

    def by_band(self, band: tuple[int, int]) -> list[Trial]:
        return [t for t in self.trials if t.band == tuple(band)]


# ---- loading and validation ----------------------------------------------------------------


def _check_layout(name: str, rows: Any) -> list[str]:
    if not isinstance(rows, list) or not rows or not all(isinstance(r, str) for r in rows):
        raise TrialsError(f"layout {name!r}: expected a list of row strings")
    if len({len(r) for r in rows}) != 1:
        raise TrialsError(f"layout {name!r}: rows have different lengths {sorted({len(r) for r in rows})}")
    bad = sorted({ch for r in rows for ch in r} - {WALL, FREE})
    if bad:
        raise TrialsError(f"layout {name!r}: unknown cell characters {bad} (use '#' wall, 'O' free)")
    walls = to_walls(rows)
    if not (walls[0].all() and walls[-1].all() and walls[:, 0].all() and walls[:, -1].all()):
        raise TrialsError(f"layout {name!r}: the border must be all wall")
    return list(rows)


def _point(name: str, value: Any) -> tuple[float, float]:
    if (not isinstance(value, (list, tuple)) or len(value) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        raise TrialsError(f"{name}: expected [row, col] numbers, got {json.dumps(value)}")
    return float(value[0]), float(value[1])


def _cell_of(walls: np.ndarray, rc: tuple[float, float]) -> tuple[int, int] | None:
    """The (row, col) cell containing rc, or None when rc lies outside the maze."""
    i, j = int(np.floor(rc[0])), int(np.floor(rc[1]))
    if not (0 <= i < walls.shape[0] and 0 <= j < walls.shape[1]):
        return None
    return i, j


def parse_trials(doc: Any) -> Trials:
    """Validate a decoded trials document; raises TrialsError (one line) on the first problem."""
    if not isinstance(doc, dict):
        raise TrialsError("expected a JSON object")
    if doc.get("format") != FORMAT:
        raise TrialsError(f"unknown format {doc.get('format')!r} (expected {FORMAT!r})")
    if not isinstance(doc.get("layouts"), dict) or not doc["layouts"]:
        raise TrialsError("'layouts' must be a non-empty object {name: [rows]}")
    layouts = {str(k): _check_layout(str(k), v) for k, v in doc["layouts"].items()}
    walls = {k: to_walls(v) for k, v in layouts.items()}
    if not isinstance(doc.get("trials"), list):
        raise TrialsError("'trials' must be a list")
    trials = []
    for n, t in enumerate(doc["trials"]):
        where = f"trial {n}"
        if not isinstance(t, dict):
            raise TrialsError(f"{where}: expected an object")
        name = t.get("layout")
        if name not in layouts:
            raise TrialsError(f"{where}: unknown layout {name!r} (have {sorted(layouts)})")
        w = walls[name]
        start, goal = _point(f"{where}: start", t.get("start")), _point(f"{where}: goal", t.get("goal"))
        s_cell, g_cell = _cell_of(w, start), _cell_of(w, goal)
        if s_cell is None:
            raise TrialsError(f"{where}: start {list(start)} is outside the {w.shape[0]}x{w.shape[1]} maze")
        if w[s_cell]:
            raise TrialsError(f"{where}: start {list(start)} is inside a wall (cell {list(s_cell)} of {name!r})")
        if g_cell is None:
            raise TrialsError(f"{where}: goal {list(goal)} is outside the {w.shape[0]}x{w.shape[1]} maze")
        if w[g_cell]:
            raise TrialsError(f"{where}: goal {list(goal)} is inside a wall (cell {list(g_cell)} of {name!r})")
        distance = int(bfs_distances(w, s_cell)[g_cell])
        if distance < 0:
            raise TrialsError(f"{where}: goal cell {list(g_cell)} is unreachable from start cell {list(s_cell)}")
        band = t.get("band", [distance, distance])
        if (not isinstance(band, list) or len(band) != 2 or not all(isinstance(b, int) for b in band)
                or band[0] > band[1]):
            raise TrialsError(f"{where}: band must be [lo, hi] integers, got {json.dumps(band)}")
        trials.append(Trial(layout=name, band=(band[0], band[1]), start=start, goal=goal, distance=distance,
                            id=int(t.get("id", n))))
    meta = doc.get("meta", {})
    return Trials(layouts=layouts, trials=trials, meta=meta if isinstance(meta, dict) else {})


def load_trials(path: str | Path) -> Trials:
    """Read and validate a trials file; every failure is a TrialsError naming the file."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except OSError as e:
        raise TrialsError(f"{path}: cannot read ({e.strerror})") from None
    except json.JSONDecodeError as e:
        raise TrialsError(f"{path}: not JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
    try:
        return parse_trials(doc)
    except TrialsError as e:
        raise TrialsError(f"{path}: {e}") from None


# ---- sampling ------------------------------------------------------------------------------


def sample_trials(
    rng: np.random.Generator,
    layouts: dict[str, list[str]],
    start_states: dict[str, np.ndarray],
    trials_per_band: int = 40,
    bands: tuple[tuple[int, int], ...] = DEFAULT_BANDS,
) -> Trials:
    """Draw trials; `start_states[name]` holds recorded positions (N, 2) in (row, col) cell units."""
    names = sorted(layouts)
    trials = []
    for lo, hi in bands:
        for k in range(trials_per_band):
            name = names[k % len(names)]  # test layouts used cyclically
            walls = to_walls(layouts[name])
            states = start_states[name]
            start = states[rng.integers(len(states))]
            s_cell = (int(np.floor(start[0])), int(np.floor(start[1])))
            dist = bfs_distances(walls, s_cell)
            in_band = np.argwhere((dist >= lo) & (dist <= hi))
            candidates = in_band if len(in_band) else np.argwhere(dist == dist.max())
            g_cell = candidates[rng.integers(len(candidates))]
            goal = g_cell + rng.uniform(0.25, 0.75, size=2)
            trials.append(Trial(layout=name, band=(lo, hi), start=(float(start[0]), float(start[1])),
                                goal=(float(goal[0]), float(goal[1])), distance=int(dist[tuple(g_cell)]),
                                id=len(trials)))
    return Trials(layouts={n: list(layouts[n]) for n in names}, trials=trials)
